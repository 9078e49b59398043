"""Real DICOM that nobody here wrote: pydicom's bundled test files, coordinates computed by hand from tags."""

from __future__ import annotations

import numpy as np
import pydicom
import pytest
from pydicom.data import get_testdata_file

from tracker_core.geometry import SlicePose, transform_points
from tracker_core.volume import Volume, VolumeError


def by_hand(ds: pydicom.Dataset, col: float, row: float) -> np.ndarray:
    """DICOM PS3.3 C.7.6.2.1.1: P = IPP + col·Δcol·rowcos + row·Δrow·colcos."""
    ipp = np.array([float(x) for x in ds.ImagePositionPatient])
    iop = np.array([float(x) for x in ds.ImageOrientationPatient])
    row_sp, col_sp = (float(x) for x in ds.PixelSpacing)
    return ipp + col * col_sp * iop[:3] + row * row_sp * iop[3:]


def test_mr_small_pixel_coordinates() -> None:
    path = get_testdata_file("MR_small.dcm")
    ds = pydicom.dcmread(path)
    vol = Volume.from_dicom(path)
    assert vol.array.shape == (1, 64, 64)
    assert vol.array.dtype == np.int16  # no rescale tags: stored values kept
    np.testing.assert_array_equal(vol.array[0], ds.pixel_array)
    # IPP = (-83.9063, -91.2000, 6.6406), IOP = axial, PixelSpacing = (0.3125, 0.3125)
    np.testing.assert_allclose(vol.voxel_to_patient([0, 0, 0]), [-83.9063, -91.2, 6.6406], atol=1e-12)
    np.testing.assert_allclose(vol.voxel_to_patient([10, 20, 0]),
                               [-83.9063 + 10 * 0.3125, -91.2 + 20 * 0.3125, 6.6406], atol=1e-12)
    for col, row in ((0, 0), (63, 0), (0, 63), (63, 63), (17, 41)):
        np.testing.assert_allclose(vol.voxel_to_patient([col, row, 0]), by_hand(ds, col, row), atol=1e-9)
        np.testing.assert_allclose(vol.patient_to_voxel(by_hand(ds, col, row)), [col, row, 0], atol=1e-9)
        # sampling at that patient point reads that pixel (array is [row, column])
        assert vol.sample(by_hand(ds, col, row)) == float(ds.pixel_array[row, col])
    # the single slice's k step comes from SliceThickness (0.8 mm) along the normal
    np.testing.assert_allclose(vol.T_patient_voxel[:3, 2], [0, 0, 0.8])
    assert vol.orientation == "LPS"
    assert vol.meta["series_uid"] == ds.SeriesInstanceUID


def test_ct_small_rescale_and_coordinates() -> None:
    path = get_testdata_file("CT_small.dcm")
    ds = pydicom.dcmread(path)
    vol = Volume.from_dicom([path])
    assert float(ds.RescaleIntercept) == -1024.0 and float(ds.RescaleSlope) == 1.0
    assert vol.array.dtype == np.float32 and vol.meta["rescaled"]
    np.testing.assert_array_equal(vol.array[0], ds.pixel_array.astype(np.float32) - 1024.0)
    for col, row in ((0, 0), (127, 127), (5, 100)):
        np.testing.assert_allclose(vol.voxel_to_patient([col, row, 0]), by_hand(ds, col, row), atol=1e-9)
    # IPP (-158.135803, -179.035797, -75.699997), spacing 0.661468: pixel (col 100, row 50)
    np.testing.assert_allclose(vol.voxel_to_patient([100, 50, 0]),
                               [-158.135803 + 66.1468, -179.035797 + 33.0734, -75.699997], atol=1e-9)


@pytest.mark.parametrize("name", ["MR_small_implicit.dcm", "MR_small_bigendian.dcm", "MR_small_RLE.dcm"])
def test_other_encodings_of_mr_small_give_the_same_volume(name: str) -> None:
    ref = Volume.from_dicom(get_testdata_file("MR_small.dcm"))
    other = Volume.from_dicom(get_testdata_file(name))
    np.testing.assert_array_equal(other.array, ref.array)
    np.testing.assert_array_equal(other.T_patient_voxel, ref.T_patient_voxel)


def test_oblique_ct_slice_coordinates_by_hand() -> None:
    # A real tilted CT slice: IOP = (1, 0, 0, 0, 0.9272, -0.3746)
    path = get_testdata_file("J2K_pixelrep_mismatch.dcm")
    ds = pydicom.dcmread(path, stop_before_pixels=True)
    pose = SlicePose.from_dicom(ds.ImagePositionPatient, ds.ImageOrientationPatient, ds.PixelSpacing,
                                (ds.Rows, ds.Columns))
    T = pose.T_patient_pixel((ds.Rows, ds.Columns), ds.PixelSpacing)
    # pixel (col 100, row 200): IPP + 100·0.431·(1,0,0) + 200·0.431·(0, 0.9272, −0.3746)
    expected = np.array([-110.2153 + 43.1, -98.1898 + 86.2 * 0.9272, 72.1446 - 86.2 * 0.3746])
    # the cosines are only given to 4 decimals, so SlicePose re-orthonormalises them (|Δ| < 1e-4 × 220 mm)
    np.testing.assert_allclose(transform_points(T, [100, 200, 0]), expected, atol=3e-3)
    np.testing.assert_allclose(transform_points(T, [100, 200, 0]), by_hand(ds, 100, 200), atol=3e-3)
    np.testing.assert_allclose(pose.normal, np.cross([1, 0, 0], [0, 0.9272, -0.3746]), atol=1e-4)
    vol = Volume.from_dicom(path)
    assert vol.array.shape == (1, 512, 512)
    assert vol.orientation[:2] == "LP"


def test_real_truncated_file_is_refused() -> None:
    path = get_testdata_file("MR_truncated.dcm")
    with pytest.raises(VolumeError, match=r"MR_truncated\.dcm: truncated pixel data: 8130 bytes, expected 8192"):
        Volume.from_dicom(path)


def test_real_multiframe_file_is_refused() -> None:
    path = get_testdata_file("rtdose.dcm")
    with pytest.raises(VolumeError, match=r"rtdose\.dcm: multi-frame image \(NumberOfFrames = 15\)"):
        Volume.from_dicom(path)


@pytest.mark.parametrize("name", ["MR_small.dcm", "CT_small.dcm", "J2K_pixelrep_mismatch.dcm"])
def test_simpleitk_agrees_on_real_files(name: str) -> None:
    sitk = pytest.importorskip("SimpleITK")
    path = get_testdata_file(name)
    img = sitk.ReadImage(path)
    vol = Volume.from_dicom(path)
    ni, nj = img.GetSize()[:2]
    # in-plane voxel corners of the slice (the k spacing of a lone slice is a reader's choice)
    corners = np.array([(i - 0.5, j - 0.5, 0.0) for i in range(0, ni + 1, 8) for j in range(0, nj + 1, 8)])
    theirs = np.array([img.TransformContinuousIndexToPhysicalPoint(tuple(c)) for c in corners])
    np.testing.assert_allclose(vol.voxel_to_patient(corners), theirs, atol=1e-6, rtol=0)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(img).astype(np.float64), vol.array.astype(np.float64))
