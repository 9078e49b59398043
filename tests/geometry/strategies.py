"""Hypothesis strategies for rigid poses and slice planes (shared by the geometry and volume tests)."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from tracker_core.geometry import rotation_from_quat_wxyz

finite = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False, allow_infinity=False)


@st.composite
def rotations(draw: st.DrawFn) -> np.ndarray:
    """Proper rotations from random quaternions (uniform enough, with near-identity cases)."""
    q = np.array([draw(finite) for _ in range(4)])
    if draw(st.booleans()) and draw(st.booleans()):
        q = np.array([1.0, 0.0, 0.0, 0.0]) + 1e-7 * q  # near identity
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    return rotation_from_quat_wxyz(q)


translations = st.lists(st.floats(min_value=-500.0, max_value=500.0, allow_nan=False), min_size=3, max_size=3).map(
    np.array)


@st.composite
def rigid_transforms(draw: st.DrawFn) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = draw(rotations())
    T[:3, 3] = draw(translations)
    return T


@st.composite
def unit_vectors(draw: st.DrawFn) -> np.ndarray:
    v = np.array([draw(finite) for _ in range(3)])
    if np.linalg.norm(v) < 1e-3:
        v = np.array([0.0, 0.0, 1.0])
    return v / np.linalg.norm(v)


#: Directions where the Access-i sign rule is on a knife edge: axes, two- and three-way ties, with
#: tiny perturbations applied by :func:`near_degenerate_unit_vectors`.
_EDGE_DIRECTIONS = [
    (1, 0, 0), (0, 1, 0), (0, 0, 1), (-1, 0, 0), (0, -1, 0), (0, 0, -1),
    (1, 1, 0), (1, -1, 0), (-1, 1, 0), (0, 1, 1), (0, 1, -1), (1, 0, -1), (-1, 0, -1),
    (1, 1, 1), (1, -1, 1), (-1, -1, 1), (-1, 1, -1), (-1, -1, -1), (1, 1, -1),
]


@st.composite
def near_degenerate_unit_vectors(draw: st.DrawFn) -> np.ndarray:
    base = np.array(draw(st.sampled_from(_EDGE_DIRECTIONS)), dtype=np.float64)
    scale = draw(st.sampled_from([0.0, 1e-15, 1e-12, 1e-10, 1e-9, 1e-8, 1e-6]))
    eps = np.array([draw(finite) for _ in range(3)]) * scale
    v = base / np.linalg.norm(base) + eps
    return v / np.linalg.norm(v)
