"""Rigid transforms: validation, inversion, composition, point/vector mapping, LPS/RAS, device frame."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tracker_core.geometry import (
    T_RAS_LPS,
    T_device_patient,
    TransformError,
    check_affine,
    check_transform,
    compose,
    invert_affine,
    invert_transform,
    lps_to_ras,
    make_transform,
    orientation_code,
    ras_to_lps,
    rotation_about_axis,
    transform_points,
    transform_vectors,
)

from .strategies import rigid_transforms, rotations, translations

SETTINGS = settings(max_examples=60, deadline=None, derandomize=True)
points_arrays = st.integers(min_value=1, max_value=20).flatmap(
    lambda n: st.lists(translations, min_size=n, max_size=n)).map(np.array)


@SETTINGS
@given(rigid_transforms())
def test_invert_transform_is_the_inverse(T: np.ndarray) -> None:
    Ti = invert_transform(T)
    np.testing.assert_allclose(Ti @ T, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(T @ Ti, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(invert_transform(Ti), T, atol=1e-9)
    check_transform(Ti)  # the inverse is itself a valid rigid transform


@SETTINGS
@given(rigid_transforms(), st.lists(st.floats(1.05, 5.0), min_size=3, max_size=3))
def test_invert_affine_of_a_scaled_transform(T: np.ndarray, spacing: list[float]) -> None:
    A = T.copy()
    A[:3, :3] = T[:3, :3] * np.array(spacing)[None, :]
    np.testing.assert_allclose(invert_affine(A) @ A, np.eye(4), atol=1e-9)
    with pytest.raises(TransformError, match="not orthonormal"):
        check_transform(A)  # voxel-scaled transforms are affine, not rigid


@SETTINGS
@given(rigid_transforms(), rigid_transforms(), rigid_transforms(), points_arrays)
def test_compose_cancels_indices_and_maps_points_like_successive_transforms(
        T_a_b: np.ndarray, T_b_c: np.ndarray, T_c_d: np.ndarray, p_d: np.ndarray) -> None:
    T_a_d = compose(T_a_b, T_b_c, T_c_d)
    np.testing.assert_allclose(T_a_d, T_a_b @ T_b_c @ T_c_d, atol=1e-9)
    step = transform_points(T_a_b, transform_points(T_b_c, transform_points(T_c_d, p_d)))
    np.testing.assert_allclose(transform_points(T_a_d, p_d), step, atol=1e-9)
    np.testing.assert_allclose(compose(T_a_d, invert_transform(T_a_d)), np.eye(4), atol=1e-9)
    assert compose().shape == (4, 4) and np.array_equal(compose(), np.eye(4))


@SETTINGS
@given(rigid_transforms(), points_arrays)
def test_transform_points_round_trip_and_shapes(T: np.ndarray, p: np.ndarray) -> None:
    q = transform_points(T, p)
    assert q.shape == p.shape
    np.testing.assert_allclose(transform_points(invert_transform(T), q), p, atol=1e-9)
    # distances are preserved by a rigid transform
    np.testing.assert_allclose(np.linalg.norm(q - q[0], axis=1), np.linalg.norm(p - p[0], axis=1), atol=1e-9)
    single = transform_points(T, p[0])
    assert single.shape == (3,)
    np.testing.assert_allclose(single, q[0])
    # homogeneous multiplication gives the same thing
    np.testing.assert_allclose((T @ np.append(p[0], 1.0))[:3], q[0], atol=1e-9)


@SETTINGS
@given(rigid_transforms(), points_arrays)
def test_transform_vectors_ignores_translation(T: np.ndarray, v: np.ndarray) -> None:
    out = transform_vectors(T, v)
    np.testing.assert_allclose(out, v @ T[:3, :3].T, atol=1e-9)
    np.testing.assert_allclose(out, transform_points(T, v) - T[:3, 3], atol=1e-9)


@SETTINGS
@given(rotations(), st.floats(-3.0, 3.0))
def test_rotation_about_axis_rotates_right_handed(R0: np.ndarray, angle: float) -> None:
    axis = R0[:, 0]
    R = rotation_about_axis(axis * 3.7, angle)  # axis need not be unit
    check_transform(make_transform(R))
    np.testing.assert_allclose(R @ axis, axis, atol=1e-12)
    # right-handed: rotating the second basis vector toward the third
    b, c = R0[:, 1], R0[:, 2]
    np.testing.assert_allclose(R @ b, np.cos(angle) * b + np.sin(angle) * c, atol=1e-12)


def test_rotation_about_z_by_90_degrees_maps_x_to_y() -> None:
    np.testing.assert_allclose(rotation_about_axis([0, 0, 1], np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)


@pytest.mark.parametrize(("bad", "match"), [
    (np.eye(3), "4x4"),
    (np.full((4, 4), np.nan), "NaN"),
    (np.vstack([np.eye(4)[:3], [[0, 0, 1, 1]]]), "last row"),
    (np.diag([1.0, 1.0, -1.0, 1.0]), "reflection"),
    (np.diag([1.0, 2.0, 1.0, 1.0]), "not orthonormal"),
    (np.diag([1.0, 0.0, 1.0, 1.0]), "singular"),
])
def test_check_transform_names_the_problem(bad: np.ndarray, match: str) -> None:
    with pytest.raises(TransformError, match=match) as e:
        check_transform(bad, name="T_robot_patient")
    assert "T_robot_patient" in str(e.value)


def test_check_affine_accepts_scaled_and_refuses_singular() -> None:
    A = np.diag([0.5, 0.5, 2.0, 1.0])
    assert check_affine(A, "T_patient_voxel") is not None
    with pytest.raises(TransformError, match="T_patient_voxel: 3x3 part is singular"):
        check_affine(np.diag([0.5, 0.0, 2.0, 1.0]), "T_patient_voxel")
    with pytest.raises(TransformError, match="not orthonormal"):
        invert_transform(A)


def test_points_must_have_three_coordinates() -> None:
    with pytest.raises(ValueError, match="3 coordinates"):
        transform_points(np.eye(4), np.zeros((5, 2)))
    with pytest.raises(ValueError, match="3 coordinates"):
        transform_vectors(np.eye(4), np.zeros(4))


@SETTINGS
@given(points_arrays)
def test_lps_ras_conversion_flips_x_and_y_only(p: np.ndarray) -> None:
    r = lps_to_ras(p)
    np.testing.assert_allclose(r, p * np.array([-1.0, -1.0, 1.0]))
    np.testing.assert_allclose(ras_to_lps(r), p)
    np.testing.assert_array_equal(T_RAS_LPS @ T_RAS_LPS, np.eye(4))


def test_patient_left_is_ras_negative_x() -> None:
    left_lps = np.array([10.0, 0.0, 0.0])  # 10 mm toward the patient's left
    assert lps_to_ras(left_lps)[0] == -10.0  # RAS +x points to the patient's right


def test_device_frame_for_head_first_supine() -> None:
    T = T_device_patient("HFS")
    check_transform(T)
    # x = sag, y = −cor, z = −tra (the Access-i contract)
    np.testing.assert_array_equal(transform_points(T, [1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    # B0 along device +z is patient −z: toward the feet
    np.testing.assert_array_equal(transform_vectors(invert_transform(T), [0.0, 0.0, 1.0]), [0.0, 0.0, -1.0])
    assert np.array_equal(T_device_patient("hfs"), T)
    with pytest.raises(ValueError, match="'FFS'"):
        T_device_patient("FFS")


def test_orientation_codes() -> None:
    assert orientation_code(np.diag([0.5, 0.5, 2.0, 1.0])) == "LPS"
    assert orientation_code(np.diag([-1.0, -1.0, 1.0, 1.0])) == "RAS"
    T = np.eye(4)
    T[:3, :3] = np.column_stack([[0, 1, 0], [0, 0, -1], [-1, 0, 0]])  # i → P, j → I, k → R
    assert orientation_code(T) == "PIR"
