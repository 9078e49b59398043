"""Unit quaternions in ``(w, x, y, z)`` order (scalar first, as viser's ``wxyz=`` uses).

See docs/conventions.md ("Quaternions"). The sign is normalised to ``w >= 0``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from .transforms import ORTHONORMAL_TOL, FloatArray, TransformError


def rotation_from_quat_wxyz(q: ArrayLike) -> FloatArray:
    """3×3 rotation matrix of the quaternion ``(w, x, y, z)``; it need not be unit (it is normalised)."""
    a = np.asarray(q, dtype=np.float64).reshape(-1)
    if a.shape != (4,) or not np.all(np.isfinite(a)):
        raise ValueError(f"quaternion must be 4 finite numbers (w, x, y, z), got {a.tolist()}")
    n = float(np.linalg.norm(a))
    if n < 1e-12:
        raise ValueError("quaternion has zero length")
    w, x, y, z = a / n
    R: FloatArray = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    return R


def quat_wxyz_from_rotation(R: ArrayLike, tol: float = ORTHONORMAL_TOL) -> FloatArray:
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of a proper 3×3 rotation (or a 4×4 transform's)."""
    M = np.asarray(R, dtype=np.float64)
    if M.shape == (4, 4):
        M = M[:3, :3]
    if M.shape != (3, 3) or not np.all(np.isfinite(M)):
        raise TransformError(f"rotation must be a finite 3x3 (or 4x4) matrix, got shape {M.shape}")
    err = float(np.max(np.abs(M.T @ M - np.eye(3))))
    if err > tol or float(np.linalg.det(M)) < 0:
        raise TransformError(f"not a proper rotation (max |RᵀR − I| = {err:.3g}, det = {np.linalg.det(M):.6f})")
    # Shepperd's method: pivot on the largest of the four squared components for stability.
    tr = float(np.trace(M))
    cand = np.array([tr, M[0, 0], M[1, 1], M[2, 2]])
    k = int(np.argmax(cand))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = np.array([0.25 * s, (M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s])
    elif k == 1:
        s = 2.0 * np.sqrt(max(1.0 + M[0, 0] - M[1, 1] - M[2, 2], 0.0))
        q = np.array([(M[2, 1] - M[1, 2]) / s, 0.25 * s, (M[0, 1] + M[1, 0]) / s, (M[0, 2] + M[2, 0]) / s])
    elif k == 2:
        s = 2.0 * np.sqrt(max(1.0 + M[1, 1] - M[0, 0] - M[2, 2], 0.0))
        q = np.array([(M[0, 2] - M[2, 0]) / s, (M[0, 1] + M[1, 0]) / s, 0.25 * s, (M[1, 2] + M[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(max(1.0 + M[2, 2] - M[0, 0] - M[1, 1], 0.0))
        q = np.array([(M[1, 0] - M[0, 1]) / s, (M[0, 2] + M[2, 0]) / s, (M[1, 2] + M[2, 1]) / s, 0.25 * s])
    q = q / float(np.linalg.norm(q))
    if q[0] < 0:
        q = -q
    out: FloatArray = q
    return out
