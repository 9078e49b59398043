"""Bad DICOM input: each case gives a VolumeError naming the file and the problem."""

from __future__ import annotations

import re
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pydicom
import pytest

from tracker_core.volume import Volume, VolumeError

from .conftest import oblique_volume


def edit(path: Path, change: Callable[[pydicom.Dataset], None]) -> None:
    ds = pydicom.dcmread(path)
    change(ds)
    ds.save_as(path)


def refused(source: object, *patterns: str) -> str:
    with pytest.raises(VolumeError) as e:
        Volume.from_dicom(source)  # type: ignore[arg-type]
    msg = str(e.value)
    for p in patterns:
        assert re.search(p, msg), f"{p!r} not in {msg!r}"
    return msg


@pytest.mark.parametrize(("keyword", "tag"), [
    ("ImageOrientationPatient", "0020,0037"),
    ("ImagePositionPatient", "0020,0032"),
    ("PixelSpacing", "0028,0030"),
    ("PixelData", "7FE0,0010"),
])
def test_missing_geometry_tag(series: list[Path], keyword: str, tag: str) -> None:
    edit(series[2], lambda ds: delattr(ds, keyword))
    refused(series[0].parent, re.escape(series[2].name), f"missing {keyword} \\({tag}\\)")


def test_inconsistent_pixel_spacing(series: list[Path]) -> None:
    edit(series[3], lambda ds: setattr(ds, "PixelSpacing", [1.1, 0.85]))
    refused(series[0].parent, re.escape(series[3].name), "inconsistent PixelSpacing", re.escape(series[0].name))


def test_inconsistent_slice_spacing(series: list[Path]) -> None:
    def shift(ds: pydicom.Dataset) -> None:
        iop = [float(x) for x in ds.ImageOrientationPatient]
        n = np.cross(iop[:3], iop[3:])
        ds.ImagePositionPatient = [float(x) for x in np.array(ds.ImagePositionPatient, dtype=float) + 0.7 * n]
    edit(series[2], shift)
    refused(series, "inconsistent slice spacing", re.escape(series[2].name))


def test_slice_off_the_line(series: list[Path]) -> None:
    def shift(ds: pydicom.Dataset) -> None:  # moves in-plane only: the gaps along the normal stay uniform
        row = np.array([float(x) for x in ds.ImageOrientationPatient[:3]])
        ds.ImagePositionPatient = [float(x) for x in np.array(ds.ImagePositionPatient, dtype=float) + 0.5 * row]
    edit(series[4], shift)
    refused(series, re.escape(series[4].name), "inconsistent slice spacing", "off the line")


def test_missing_slice(series: list[Path]) -> None:
    series[3].unlink()
    refused(series[0].parent, "missing slice", re.escape(series[2].name), re.escape(series[4].name),
            "gap of 4.6000 mm", "spacing is 2.3000 mm")


def test_missing_slices_in_a_short_series(tmp_path: Path) -> None:
    paths = oblique_volume(shape_kji=(5, 3, 3)).to_dicom(tmp_path / "short")
    for p in paths[1:3]:
        p.unlink()
    refused([paths[0], paths[3], paths[4]], "missing slice", re.escape(paths[0].name), re.escape(paths[3].name),
            r"2 slice\(s\) missing")


def test_duplicate_slice(series: list[Path]) -> None:
    shutil.copy(series[1], series[1].with_name("copy.dcm"))
    refused(series[0].parent, "duplicate slice position")


def test_mixed_series_by_uid(series: list[Path]) -> None:
    edit(series[1], lambda ds: setattr(ds, "SeriesInstanceUID", pydicom.uid.generate_uid()))
    refused(series[0].parent, re.escape(series[1].name), "mixed series: SeriesInstanceUID")


def test_mixed_series_from_two_folders(tmp_path: Path, series: list[Path]) -> None:
    other = oblique_volume(seed=5).to_dicom(tmp_path / "other")
    refused(series[:3] + other[3:], "mixed series", re.escape(other[3].name))


def test_series_uid_picks_one_series_out_of_a_mixed_folder(tmp_path: Path) -> None:
    a, b = oblique_volume(seed=1), oblique_volume(shape_kji=(3, 4, 4), seed=2)
    pa = a.to_dicom(tmp_path / "mixed", prefix="a")
    b.to_dicom(tmp_path / "b")
    for p in sorted((tmp_path / "b").iterdir()):
        shutil.copy(p, tmp_path / "mixed" / f"b_{p.name}")
    (tmp_path / "mixed" / "DICOMDIR").write_bytes(b"skipped by name")
    refused(tmp_path / "mixed", "mixed series", "2 series among the files", "series_uid=")
    uid = str(pydicom.dcmread(pa[0]).SeriesInstanceUID)
    got = Volume.from_dicom(tmp_path / "mixed", series_uid=uid)
    np.testing.assert_array_equal(got.array, a.array)
    with pytest.raises(VolumeError, match=r"no file of series 1\.2\.3 among 9 file\(s\); series found: "):
        Volume.from_dicom(tmp_path / "mixed", series_uid="1.2.3")


def test_image_size_mismatch(tmp_path: Path, series: list[Path]) -> None:
    vol = oblique_volume(shape_kji=(6, 4, 7), seed=1)
    small = vol.to_dicom(tmp_path / "small", series_uid=str(pydicom.dcmread(series[0]).SeriesInstanceUID))
    refused([series[0], small[1]], re.escape(small[1].name), "image size 4 x 7 differs from 5 x 7")


def test_truncated_pixel_data(series: list[Path]) -> None:
    data = series[2].read_bytes()
    series[2].write_bytes(data[:-20])
    refused(series[0].parent, re.escape(series[2].name), "truncated pixel data: 50 bytes, expected 70")


def test_non_orthonormal_orientation(series: list[Path]) -> None:
    for p in series:
        edit(p, lambda ds: setattr(ds, "ImageOrientationPatient", [1, 0, 0, 0.2, 0.98, 0]))
    refused(series[0].parent, re.escape(series[0].name), "unusable geometry", "not orthogonal")


def test_non_unit_orientation(series: list[Path]) -> None:
    edit(series[0], lambda ds: setattr(ds, "ImageOrientationPatient", [1, 0, 0, 0, 2, 0]))
    refused(series, re.escape(series[0].name), "column cosine is not unit length")


def test_orientation_differs_between_slices(series: list[Path]) -> None:
    c, s = np.cos(0.01), np.sin(0.01)
    edit(series[5], lambda ds: setattr(ds, "ImageOrientationPatient", [c, s, 0, -s, c, 0]))
    refused(series, re.escape(series[5].name), "ImageOrientationPatient .* differs from")


def test_unreadable_file(series: list[Path]) -> None:
    series[1].write_bytes(b"not a dicom file at all" * 20)
    refused(series[0].parent, re.escape(series[1].name), "not a readable DICOM file")


def test_nonexistent_file_and_empty_folder(tmp_path: Path) -> None:
    refused(tmp_path / "nope.dcm", "nope.dcm: not a readable DICOM file")
    (tmp_path / "empty").mkdir()
    refused(tmp_path / "empty", "folder holds no files")
    refused([], "no DICOM files given")


def test_single_slice_without_thickness(series: list[Path]) -> None:
    def strip(ds: pydicom.Dataset) -> None:
        del ds.SliceThickness
        del ds.SpacingBetweenSlices
    edit(series[0], strip)
    refused(series[0], re.escape(series[0].name), "neither")


def test_bad_rescale(series: list[Path]) -> None:
    edit(series[0], lambda ds: setattr(ds, "RescaleSlope", 0))
    refused(series, "RescaleSlope is 0")


def test_writer_refusals(tmp_path: Path) -> None:
    vol = oblique_volume()
    vol.to_dicom(tmp_path / "a")
    with pytest.raises(VolumeError, match="not empty"):
        vol.to_dicom(tmp_path / "a")
    bad = vol.array.astype(float)
    bad[0, 0, 0] = np.nan
    with pytest.raises(VolumeError, match="NaN"):
        Volume(bad, vol.T_patient_voxel).to_dicom(tmp_path / "b")
    T = vol.T_patient_voxel.copy()
    T[:3, 1] += 0.1 * T[:3, 0]
    with pytest.raises(VolumeError, match=r"i and j axes .* not orthogonal"):
        Volume(vol.array, T).to_dicom(tmp_path / "c")
