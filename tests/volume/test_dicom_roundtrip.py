"""Writing a series and reading it back, with SimpleITK as the independent reference reader."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pydicom
import pytest

from tracker_core.geometry import rotation_about_axis
from tracker_core.volume import Volume

from .conftest import oblique_volume

sitk = pytest.importorskip("SimpleITK")


def read_with_sitk(folder: Path) -> sitk.Image:
    names = sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(folder))  # SimpleITK orders the slices itself
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(names)
    return reader.Execute()


def voxel_corners(shape_ijk: tuple[int, int, int]) -> np.ndarray:
    """Every voxel corner of the volume: all half-integer indices from −½ to n − ½."""
    axes = [np.arange(n + 1) - 0.5 for n in shape_ijk]
    return np.array(list(itertools.product(*axes)))


def test_simpleitk_agrees_on_every_voxel_corner(tmp_path: Path, volume: Volume) -> None:
    paths = volume.to_dicom(tmp_path / "s")
    assert len(paths) == volume.array.shape[0]
    img = read_with_sitk(tmp_path / "s")
    back = Volume.from_dicom(tmp_path / "s")
    assert img.GetSize() == volume.shape_ijk  # ITK size is (i, j, k)
    corners = voxel_corners(volume.shape_ijk)
    assert len(corners) == 8 * 6 * 7
    theirs = np.array([img.TransformContinuousIndexToPhysicalPoint(tuple(float(x) for x in c)) for c in corners])
    np.testing.assert_allclose(back.voxel_to_patient(corners), theirs, atol=1e-6, rtol=0)
    np.testing.assert_allclose(volume.voxel_to_patient(corners), theirs, atol=1e-6, rtol=0)
    # both readers put the same value in the same [k, j, i] cell
    np.testing.assert_array_equal(sitk.GetArrayFromImage(img), volume.array)
    np.testing.assert_array_equal(back.array, volume.array)
    assert back.orientation == volume.orientation


def test_float_volume_is_written_with_rescale(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    f = rng.normal(size=(4, 6, 5)) * 250.0 + 10.0
    vol = Volume.from_axes(f, [1.0, 2.0, 3.0], [1.5, 1.5, 3.0], rotation_about_axis([0, 1, 1], 0.4))
    paths = vol.to_dicom(tmp_path / "f")
    ds = pydicom.dcmread(paths[0])
    assert ds.file_meta.TransferSyntaxUID == pydicom.uid.ExplicitVRLittleEndian
    assert ds.BitsAllocated == 16 and ds.PixelRepresentation == 0 and ds.pixel_array.dtype == np.uint16
    slope = float(ds.RescaleSlope)
    assert slope == pytest.approx((f.max() - f.min()) / 65535)
    back = Volume.from_dicom(tmp_path / "f")
    assert back.array.dtype == np.float32
    assert np.abs(back.array - f).max() <= 0.5 * slope + 1e-4  # quantised to half a step
    np.testing.assert_allclose(sitk.GetArrayFromImage(read_with_sitk(tmp_path / "f")), back.array, atol=1e-3)


def test_negative_integers_are_exact_with_an_intercept(tmp_path: Path) -> None:
    arr = np.arange(-1000, -1000 + 2 * 3 * 4, dtype=np.int32).reshape(2, 3, 4)
    Volume.from_axes(arr, [0, 0, 0], [1, 1, 1]).to_dicom(tmp_path / "n")
    back = Volume.from_dicom(tmp_path / "n")
    np.testing.assert_array_equal(back.array, arr)
    assert float(pydicom.dcmread(back.meta["paths"][0]).RescaleIntercept) == -1000.0


def test_written_files_are_a_valid_mr_series(tmp_path: Path, volume: Volume) -> None:
    paths = volume.to_dicom(tmp_path / "s", series_description="pre-op TrueFISP", slice_thickness_mm=1.5)
    dss = [pydicom.dcmread(p) for p in paths]
    assert {d.SOPClassUID for d in dss} == {"1.2.840.10008.5.1.4.1.1.4"}  # MR Image Storage
    assert len({d.SOPInstanceUID for d in dss}) == len(dss)
    assert len({d.SeriesInstanceUID for d in dss}) == 1 and len({d.StudyInstanceUID for d in dss}) == 1
    assert len({d.FrameOfReferenceUID for d in dss}) == 1
    for d in dss:
        assert d.SOPInstanceUID.is_valid and d.SeriesInstanceUID.is_valid
        assert d.file_meta.MediaStorageSOPInstanceUID == d.SOPInstanceUID
        assert d.Modality == "MR" and d.SeriesDescription == "pre-op TrueFISP"
    assert [d.InstanceNumber for d in dss] == list(range(1, len(dss) + 1))
    assert float(dss[0].SliceThickness) == 1.5
    assert float(dss[0].SpacingBetweenSlices) == pytest.approx(2.3)
    # PixelSpacing is (row spacing, column spacing) = (spacing along j, spacing along i)
    assert [float(x) for x in dss[0].PixelSpacing] == pytest.approx([1.1, 0.8])
    ipp = np.array([[float(x) for x in d.ImagePositionPatient] for d in dss])
    np.testing.assert_allclose(ipp, volume.voxel_to_patient([[0, 0, k] for k in range(len(dss))]), atol=1e-9)
    assert Volume.from_dicom(paths).meta["slice_thickness_mm"] == 1.5


def test_shuffled_file_order_reads_the_same(tmp_path: Path, volume: Volume) -> None:
    paths = volume.to_dicom(tmp_path / "s")
    rng = np.random.default_rng(1)
    back = Volume.from_dicom([paths[i] for i in rng.permutation(len(paths))])
    np.testing.assert_array_equal(back.array, volume.array)
    np.testing.assert_allclose(back.T_patient_voxel, volume.T_patient_voxel, atol=1e-9)


def test_left_handed_volume_reads_back_reordered_along_the_normal(tmp_path: Path) -> None:
    vol = oblique_volume()
    T = vol.T_patient_voxel.copy()
    n = vol.array.shape[0]
    T[:3, 3] += (n - 1) * T[:3, 2]
    T[:3, 2] *= -1  # k now runs against row × column
    flipped = Volume(vol.array[::-1].copy(), T)
    flipped.to_dicom(tmp_path / "l")
    back = Volume.from_dicom(tmp_path / "l")
    assert np.linalg.det(back.T_patient_voxel[:3, :3]) > 0
    # same image in space: the canonical (ascending) order is the original volume
    np.testing.assert_array_equal(back.array, vol.array)
    np.testing.assert_allclose(back.T_patient_voxel, vol.T_patient_voxel, atol=1e-9)
    img = read_with_sitk(tmp_path / "l")
    np.testing.assert_array_equal(sitk.GetArrayFromImage(img), back.array)


def test_tilted_series_keeps_its_true_slice_step(tmp_path: Path, volume: Volume) -> None:
    T = volume.T_patient_voxel.copy()
    T[:3, 2] += 0.4 * T[:3, 1]  # gantry-tilt style shear: slices step partly along j
    sheared = Volume(volume.array, T)
    sheared.to_dicom(tmp_path / "t")
    back = Volume.from_dicom(tmp_path / "t")
    np.testing.assert_allclose(back.T_patient_voxel, T, atol=1e-9)
