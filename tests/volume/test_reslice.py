"""Reslicing and sampling: own-axes slices are exact, oblique slices follow the geometry, slabs average."""

from __future__ import annotations

import numpy as np
import pytest
from geometry.strategies import rotations, unit_vectors
from hypothesis import given, settings
from hypothesis import strategies as st

from tracker_core.geometry import SlicePose, rotation_about_axis, transform_points
from tracker_core.volume import Volume, VolumeError, slab_offsets

from .conftest import oblique_volume

SETTINGS = settings(max_examples=40, deadline=None, derandomize=True)


def linear_volume(shape_kji: tuple[int, int, int] = (12, 14, 16)) -> tuple[Volume, np.ndarray]:
    """A volume whose value is a linear function of patient position (trilinear reproduces it exactly)."""
    g = np.array([0.7, -1.3, 2.1])  # value gradient per patient mm
    R = rotation_about_axis([1, -2, 0.5], 0.9)
    k, j, i = np.mgrid[0:shape_kji[0], 0:shape_kji[1], 0:shape_kji[2]]
    vol = Volume.from_axes(np.zeros(shape_kji), [5.0, -3.0, 11.0], [1.2, 0.9, 2.0], R)
    ijk = np.stack([i, j, k], axis=-1).reshape(-1, 3).astype(float)
    vol.array = (vol.voxel_to_patient(ijk) @ g + 100.0).reshape(shape_kji)
    return vol, g


def test_own_axial_slices_are_reproduced_exactly(volume: Volume) -> None:
    for k in range(volume.array.shape[0]):
        pose, shape, spacing = volume.slice_pose(k)
        image, T = volume.reslice(pose, shape, spacing, order=1)
        np.testing.assert_array_equal(image, volume.array[k])
        # and the returned T_patient_pixel is the stored slice's geometry
        np.testing.assert_allclose(transform_points(T, [[0, 0, 0], [3, 2, 0]]),
                                   volume.voxel_to_patient([[0, 0, k], [3, 2, k]]), atol=1e-9)
        nearest, _ = volume.reslice(pose, shape, spacing, order=0)
        np.testing.assert_array_equal(nearest, volume.array[k])


def test_own_sagittal_cut_is_reproduced_exactly(volume: Volume) -> None:
    D, sp = volume.directions, volume.spacing
    ni, nj, nk = volume.shape_ijk
    for i0 in (0, 3, ni - 1):
        centre = volume.voxel_to_patient([i0, (nj - 1) / 2, (nk - 1) / 2])
        pose = SlicePose(centre, D[:, 0], D[:, 1], D[:, 2])  # phase = +j, read = +k, normal = j × k = +i
        image, _ = volume.reslice(pose, (nk, nj), (sp[2], sp[1]))
        np.testing.assert_array_equal(image, volume.array[:, :, i0])


def test_cubic_reslice_interpolates_at_voxel_centres(volume: Volume) -> None:
    pose, shape, spacing = volume.slice_pose(2)
    image, _ = volume.reslice(pose, shape, spacing, order=3)
    np.testing.assert_allclose(image, volume.array[2], atol=1e-6)


@SETTINGS
@given(unit_vectors(), st.floats(-3.0, 3.0), st.floats(0.3, 1.5))
def test_oblique_reslice_follows_the_geometry(n: np.ndarray, offset: float, pixel_mm: float) -> None:
    vol, g = linear_volume()
    pose = SlicePose.from_normal(vol.centre_patient + offset * n, n).normalized_for_access_i()
    image, T = vol.reslice(pose, (9, 11), (pixel_mm, pixel_mm * 1.1), fill_value=np.nan)
    v, u = np.mgrid[0:9, 0:11]
    pts = transform_points(T, np.column_stack([u.ravel(), v.ravel(), np.zeros(u.size)]))
    expected = (pts @ g + 100.0).reshape(9, 11)
    ijk = vol.patient_to_voxel(pts)
    # between the outermost voxel centres trilinear interpolation reproduces the linear function
    core = np.all((ijk >= 0) & (ijk <= np.array(vol.shape_ijk) - 1), axis=1).reshape(9, 11)
    assert core.sum() > 50  # a small slice through the centre stays mostly inside
    np.testing.assert_allclose(image[core], expected[core], atol=1e-9)
    # in the outer half voxel the edge voxel is read (finite); beyond it, the fill value
    edge = np.all((ijk >= -0.5) & (ijk <= np.array(vol.shape_ijk) - 0.5), axis=1).reshape(9, 11)
    assert np.all(np.isfinite(image[edge])) and np.all(np.isnan(image[~edge]))
    np.testing.assert_allclose(pose.signed_distance(pts), 0.0, atol=1e-9)


def test_slab_of_a_linear_volume_equals_the_thin_slice() -> None:
    vol, _ = linear_volume()
    pose = SlicePose.from_normal(vol.centre_patient, [0.2, 0.3, 0.93]).normalized_for_access_i()
    thin, T_thin = vol.reslice(pose, (8, 8), (1.0, 1.0))
    thick, T_thick = vol.reslice_slab(pose, (8, 8), (1.0, 1.0), thickness_mm=5.0)
    np.testing.assert_allclose(thick, thin, atol=1e-9)
    np.testing.assert_array_equal(T_thin, T_thick)
    via_kw, _ = vol.reslice(pose, (8, 8), (1.0, 1.0), thickness_mm=5.0)
    np.testing.assert_array_equal(via_kw, thick)


def test_slab_averages_a_thin_bright_layer() -> None:
    # one bright slice (value 1) in a dark volume, 2 mm slice spacing; a 10 mm slab centred on it sees
    # the trilinear hat of area 2 mm, so the mean over 10 mm is 0.2
    arr = np.zeros((15, 6, 6))
    arr[7] = 1.0
    vol = Volume.from_axes(arr, [0, 0, 0], [1.0, 1.0, 2.0])
    pose, shape, spacing = vol.slice_pose(7)
    thin, _ = vol.reslice(pose, shape, spacing)
    np.testing.assert_array_equal(thin, 1.0)
    thick, _ = vol.reslice_slab(pose, shape, spacing, thickness_mm=10.0, n_samples=400)
    np.testing.assert_allclose(thick, 0.2, rtol=1e-3)
    # default sampling (at most half the smallest voxel spacing apart) is exact for this hat
    default, _ = vol.reslice_slab(pose, shape, spacing, thickness_mm=10.0)
    np.testing.assert_allclose(default, 0.2, atol=1e-12)
    # a slab thinner than the layer's hat averages the hat over |w| <= 0.5 mm: 1 − 0.25/2 = 0.875
    np.testing.assert_allclose(vol.reslice_slab(pose, shape, spacing, 1.0, n_samples=1000)[0], 0.875, rtol=1e-4)


def test_slab_offsets() -> None:
    np.testing.assert_array_equal(slab_offsets(0.0, None, [1, 1, 1]), [0.0])
    np.testing.assert_allclose(slab_offsets(5.0, 5, [1, 1, 1]), [-2, -1, 0, 1, 2])
    assert len(slab_offsets(5.0, None, [1.5, 1.5, 1.5])) == 7  # ceil(2 · 5 / 1.5)
    with pytest.raises(VolumeError, match="thickness"):
        slab_offsets(-1.0, None, [1, 1, 1])
    with pytest.raises(VolumeError, match="n_samples"):
        slab_offsets(5.0, 0, [1, 1, 1])


def test_fill_value_and_half_voxel_edge() -> None:
    arr = np.arange(2 * 3 * 4, dtype=float).reshape(2, 3, 4) + 1.0
    vol = Volume.from_axes(arr, [0, 0, 0], [1.0, 1.0, 1.0])
    # within half a voxel of the outermost centre: the edge voxel; beyond: fill
    assert vol.sample([-0.5, 0.0, 0.0]) == arr[0, 0, 0]
    assert vol.sample([3.5, 2.0, 1.0]) == arr[1, 2, 3]
    assert vol.sample([-0.51, 0.0, 0.0], fill_value=-7.0) == -7.0
    assert vol.sample([0.0, 0.0, 1.6], fill_value=-7.0) == -7.0
    pose = SlicePose.from_normal([100.0, 0, 0], [0, 0, 1])
    image, _ = vol.reslice(pose, (4, 4), (1.0, 1.0), fill_value=-3.0)
    np.testing.assert_array_equal(image, -3.0)


def test_sample_is_trilinear() -> None:
    arr = np.zeros((2, 2, 2))
    arr[1, 1, 1] = 8.0
    vol = Volume.from_axes(arr, [0, 0, 0], [2.0, 2.0, 2.0])
    # at voxel coordinate (0.5, 0.5, 0.5) the corner weight is 1/8
    assert vol.sample([1.0, 1.0, 1.0]) == pytest.approx(1.0)
    out = vol.sample([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(out, [1.0, 8.0, 0.0])
    vol2, g = linear_volume()
    rng = np.random.default_rng(0)
    ijk = rng.uniform(0, 1, size=(50, 3)) * (np.array(vol2.shape_ijk) - 1)
    pts = vol2.voxel_to_patient(ijk)
    np.testing.assert_allclose(vol2.sample(pts), pts @ g + 100.0, atol=1e-9)


@SETTINGS
@given(rotations(), st.lists(st.floats(0.2, 4.0), min_size=3, max_size=3))
def test_patient_voxel_round_trip(R: np.ndarray, spacing: list[float]) -> None:
    vol = Volume.from_axes(np.zeros((2, 2, 2)), [3.0, -4.0, 5.0], spacing, R)
    ijk = np.array([[0, 0, 0], [1.5, -2.0, 7.25], [10, 20, 30]], dtype=float)
    np.testing.assert_allclose(vol.patient_to_voxel(vol.voxel_to_patient(ijk)), ijk, atol=1e-9)
    np.testing.assert_allclose(vol.spacing, spacing, rtol=1e-12)
    np.testing.assert_allclose(vol.directions, R, atol=1e-12)
    np.testing.assert_allclose(vol.T_voxel_patient @ vol.T_patient_voxel, np.eye(4), atol=1e-9)


def test_reslice_refuses_bad_arguments(volume: Volume) -> None:
    pose, shape, spacing = volume.slice_pose(0)
    with pytest.raises(VolumeError, match="order"):
        volume.reslice(pose, shape, spacing, order=7)
    with pytest.raises(VolumeError, match="shape"):
        volume.reslice(pose, (0, 4), spacing)
    with pytest.raises(VolumeError, match="SlicePose"):
        volume.reslice("axial", shape, spacing)  # type: ignore[arg-type]
    with pytest.raises(VolumeError, match="slice index 9"):
        volume.slice_pose(9)
    with pytest.raises(VolumeError, match="shape"):
        volume.sample(np.zeros((4, 2)))


def test_repr_shows_orientation_and_spacing() -> None:
    vol = oblique_volume()
    text = repr(vol)
    assert "shape[k,j,i]=(6, 5, 7)" in text and "spacing_ijk=(0.8, 1.1, 2.3) mm" in text
    assert f"orientation={vol.orientation}" in text
    T = np.eye(4)
    T[:3, :3] = np.column_stack([[0, 1, 0], [0, 0, -1], [-1, 0, 0]])
    assert "orientation=PIR" in repr(Volume(np.zeros((1, 1, 1)), T))
    with pytest.raises(VolumeError, match="3D"):
        Volume(np.zeros((2, 2)), np.eye(4))


def test_boolean_masks_interpolate_as_zero_one() -> None:
    mask = np.zeros((1, 2, 2), dtype=bool)
    mask[0, 0, 1] = True
    vol = Volume.from_axes(mask, [0, 0, 0], [1.0, 1.0, 1.0])
    np.testing.assert_allclose(vol.sample([[0.5, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), [0.5, 1.0, 0.0])
