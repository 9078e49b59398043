"""wxyz quaternions (scalar first, as viser uses)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings

from tracker_core.geometry import TransformError, quat_wxyz_from_rotation, rotation_about_axis, rotation_from_quat_wxyz

from .strategies import rotations

SETTINGS = settings(max_examples=80, deadline=None, derandomize=True)


@SETTINGS
@given(rotations())
def test_matrix_quaternion_round_trip(R: np.ndarray) -> None:
    q = quat_wxyz_from_rotation(R)
    assert q.shape == (4,) and q[0] >= 0
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12
    np.testing.assert_allclose(rotation_from_quat_wxyz(q), R, atol=1e-12)
    np.testing.assert_allclose(quat_wxyz_from_rotation(rotation_from_quat_wxyz(q)), q, atol=1e-12)


def test_scalar_first_order() -> None:
    q = quat_wxyz_from_rotation(rotation_about_axis([0, 0, 1], np.pi / 2))
    np.testing.assert_allclose(q, [np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)], atol=1e-15)
    # 180° turns (w = 0) take the non-trace branches
    for axis in np.eye(3):
        q = quat_wxyz_from_rotation(rotation_about_axis(axis, np.pi))
        np.testing.assert_allclose(np.abs(q), np.concatenate([[0.0], axis]), atol=1e-12)


@SETTINGS
@given(rotations())
def test_agrees_with_viser(R: np.ndarray) -> None:
    tf = pytest.importorskip("viser.transforms")
    theirs = np.asarray(tf.SO3.from_matrix(R).wxyz)
    ours = quat_wxyz_from_rotation(R)
    assert min(np.abs(theirs - ours).max(), np.abs(theirs + ours).max()) < 1e-9


def test_refuses_non_rotations() -> None:
    with pytest.raises(TransformError, match="not a proper rotation"):
        quat_wxyz_from_rotation(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(TransformError, match="not a proper rotation"):
        quat_wxyz_from_rotation(np.diag([1.0, 2.0, 1.0]))
    with pytest.raises(ValueError, match="zero length"):
        rotation_from_quat_wxyz([0, 0, 0, 0])
    with pytest.raises(ValueError, match="4 finite"):
        rotation_from_quat_wxyz([1, 0, 0])
