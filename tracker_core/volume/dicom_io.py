"""Reading and writing single-frame DICOM series (MR/CT) with their geometry.

Geometry comes only from ImagePositionPatient (0020,0032: centre of the first pixel),
ImageOrientationPatient (0020,0037: row cosine, column cosine) and PixelSpacing (0028,0030: row
spacing, column spacing); slices are ordered by IPP projected on ``row_cosine × column_cosine``
(ascending), never by SliceLocation or InstanceNumber. See docs/conventions.md.

The functions here work on ``(array[k, j, i], T_patient_voxel, meta)``; :class:`tracker_core.volume.Volume`
wraps them as ``Volume.from_dicom`` / ``Volume.to_dicom``.
"""

from __future__ import annotations

import datetime as _dt
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pydicom
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.errors import InvalidDicomError
from pydicom.uid import (
    PYDICOM_IMPLEMENTATION_UID,
    UID,
    ExplicitVRLittleEndian,
    UncompressedTransferSyntaxes,
    generate_uid,
)
from pydicom.valuerep import DSfloat

from tracker_core.geometry import FloatArray, GeometryError, SlicePose

from .errors import VolumeError

PathLike = str | os.PathLike[str]

#: MR Image Storage SOP class.
MR_IMAGE_STORAGE = UID("1.2.840.10008.5.1.4.1.1.4")
#: Largest difference allowed between the orientation cosines of two slices of one series.
ORIENTATION_TOL = 1e-4
#: Relative tolerance on PixelSpacing agreement and on the uniformity of slice gaps.
SPACING_RTOL = 1e-3
#: Absolute floor (mm) of the slice-position tolerance (DICOM DS values carry limited digits).
POSITION_ATOL_MM = 1e-4


# ---------------------------------------------------------------------------------------------- reading
def _expand_paths(paths: PathLike | Iterable[PathLike]) -> list[Path]:
    if isinstance(paths, str | os.PathLike):
        p = Path(paths)
        if p.is_dir():
            files = sorted(q for q in p.iterdir()
                           if q.is_file() and not q.name.startswith(".") and q.name.upper() != "DICOMDIR")
            if not files:
                raise VolumeError(f"{p}: folder holds no files")
            return files
        return [p]
    out = [Path(q) for q in paths]
    if not out:
        raise VolumeError("no DICOM files given")
    return out


def _read(path: Path) -> Dataset:
    try:
        return pydicom.dcmread(path)
    except (InvalidDicomError, OSError, EOFError, ValueError, TypeError, KeyError, AttributeError) as e:
        raise VolumeError(f"{path}: not a readable DICOM file ({type(e).__name__}: {e})") from e


def _require(ds: Dataset, path: Path, keyword: str, tag: str) -> Any:
    value = ds.get(keyword)
    if value is None or (hasattr(value, "__len__") and len(value) == 0):
        raise VolumeError(f"{path}: missing {keyword} ({tag})")
    return value


def _floats(value: Any, path: Path, keyword: str, n: int) -> FloatArray:
    try:
        a = np.array([float(x) for x in value], dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise VolumeError(f"{path}: {keyword} is not numeric ({value!r})") from e
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise VolumeError(f"{path}: {keyword} must be {n} finite numbers, got {list(value)!r}")
    return a


def _optional_float(ds: Dataset, path: Path, keyword: str, default: float) -> float:
    value = ds.get(keyword)
    if value is None or value == "":
        return default
    try:
        out = float(value)
    except (TypeError, ValueError) as e:
        raise VolumeError(f"{path}: {keyword} is not a number ({value!r})") from e
    if not np.isfinite(out):
        raise VolumeError(f"{path}: {keyword} is not finite ({value!r})")
    return out


class _Slice:
    """What one file contributes: its geometry, identity and (still encoded) pixel data."""

    def __init__(self, path: Path, ds: Dataset) -> None:
        self.path = path
        self.ds = ds
        nframes = ds.get("NumberOfFrames")
        if nframes is not None and int(nframes) > 1:
            raise VolumeError(f"{path}: multi-frame image (NumberOfFrames = {nframes}); only single-frame series "
                              "are supported")
        self.ipp = _floats(_require(ds, path, "ImagePositionPatient", "0020,0032"), path, "ImagePositionPatient", 3)
        self.iop = _floats(_require(ds, path, "ImageOrientationPatient", "0020,0037"), path,
                           "ImageOrientationPatient", 6)
        self.pixel_spacing = _floats(_require(ds, path, "PixelSpacing", "0028,0030"), path, "PixelSpacing", 2)
        self.rows = int(_require(ds, path, "Rows", "0028,0010"))
        self.cols = int(_require(ds, path, "Columns", "0028,0011"))
        if "PixelData" not in ds:
            raise VolumeError(f"{path}: missing PixelData (7FE0,0010)")
        spp = int(ds.get("SamplesPerPixel", 1))
        if spp != 1:
            raise VolumeError(f"{path}: SamplesPerPixel = {spp}; only greyscale images are supported")
        try:
            pose = SlicePose.from_dicom(self.ipp, self.iop, self.pixel_spacing, (self.rows, self.cols))
        except GeometryError as e:
            raise VolumeError(f"{path}: unusable geometry: {e} (ImageOrientationPatient = {self.iop.tolist()}, "
                              f"PixelSpacing = {self.pixel_spacing.tolist()})") from e
        self.row_cos, self.col_cos, self.normal = pose.phase, pose.read, pose.normal
        self.series_uid = str(ds.get("SeriesInstanceUID", ""))
        self.slope = _optional_float(ds, path, "RescaleSlope", 1.0)
        self.intercept = _optional_float(ds, path, "RescaleIntercept", 0.0)
        if self.slope == 0.0:
            raise VolumeError(f"{path}: RescaleSlope is 0")

    def pixels(self) -> np.ndarray:
        ds, path = self.ds, self.path
        ts = ds.file_meta.get("TransferSyntaxUID") if hasattr(ds, "file_meta") else None
        if ts is None or ts in UncompressedTransferSyntaxes:
            bits = int(ds.get("BitsAllocated", 16))
            expected = self.rows * self.cols * bits // 8
            got = len(ds.PixelData)
            if got < expected:
                raise VolumeError(f"{path}: truncated pixel data: {got} bytes, expected {expected} "
                                  f"({self.rows} x {self.cols} x {bits} bits)")
        try:
            a = np.asarray(ds.pixel_array)
        except Exception as e:  # pydicom raises many types for corrupt or undecodable data
            raise VolumeError(f"{path}: cannot decode pixel data ({type(e).__name__}: {e})") from e
        if a.shape != (self.rows, self.cols):
            raise VolumeError(f"{path}: pixel data has shape {a.shape}, expected ({self.rows}, {self.cols})")
        return a


def read_dicom_series(paths: PathLike | Iterable[PathLike], series_uid: str | None = None
                      ) -> tuple[np.ndarray, FloatArray, dict[str, Any]]:
    """Read a single-frame MR/CT series: ``(array[k, j, i], T_patient_voxel, meta)``.

    ``paths`` is a folder (every non-hidden file in it), one file, or an iterable of files. Checks that
    every slice has IPP/IOP/PixelSpacing, that orientation, pixel spacing, image size and
    SeriesInstanceUID agree, that the slice positions are distinct, evenly spaced and on one line (no
    missing slice), and that the pixel data is complete. RescaleSlope/RescaleIntercept are applied:
    the array is float32 when any slice has a slope ≠ 1 or intercept ≠ 0, the stored dtype otherwise.
    With ``series_uid``, only the files of that series are used (the others need only be readable), so
    a folder holding several series can be read one series at a time.
    Raises :class:`VolumeError` naming the file and the problem.
    """
    files = _expand_paths(paths)
    datasets = [(p, _read(p)) for p in files]
    if series_uid is not None:
        found = sorted({str(ds.get("SeriesInstanceUID", "")) for _, ds in datasets})
        datasets = [(p, ds) for p, ds in datasets if str(ds.get("SeriesInstanceUID", "")) == series_uid]
        if not datasets:
            raise VolumeError(f"no file of series {series_uid} among {len(files)} file(s); series found: "
                              f"{', '.join(found)}")
    slices = [_Slice(p, ds) for p, ds in datasets]
    ref = slices[0]
    for s in slices[1:]:
        if s.series_uid != ref.series_uid:
            n_series = len({t.series_uid for t in slices})
            raise VolumeError(f"{s.path}: mixed series: SeriesInstanceUID {s.series_uid or '(none)'} differs from "
                              f"{ref.series_uid or '(none)'} in {ref.path} ({n_series} series among the files; "
                              "pass series_uid= to read one)")
        if (s.rows, s.cols) != (ref.rows, ref.cols):
            raise VolumeError(f"{s.path}: image size {s.rows} x {s.cols} differs from {ref.rows} x {ref.cols} "
                              f"in {ref.path}")
        d = float(np.max(np.abs(s.iop - ref.iop)))
        if d > ORIENTATION_TOL:
            raise VolumeError(f"{s.path}: ImageOrientationPatient {s.iop.tolist()} differs from {ref.iop.tolist()} "
                              f"in {ref.path} (max difference {d:.3g})")
        if np.any(np.abs(s.pixel_spacing - ref.pixel_spacing) > SPACING_RTOL * ref.pixel_spacing):
            raise VolumeError(f"{s.path}: inconsistent PixelSpacing {s.pixel_spacing.tolist()} vs "
                              f"{ref.pixel_spacing.tolist()} in {ref.path}")

    normal = ref.normal
    dist = np.array([float(s.ipp @ normal) for s in slices])
    order = np.argsort(dist, kind="stable")
    slices = [slices[i] for i in order]
    dist = dist[order]
    n = len(slices)
    T = np.eye(4)
    T[:3, 0] = ref.row_cos * ref.pixel_spacing[1]
    T[:3, 1] = ref.col_cos * ref.pixel_spacing[0]
    T[:3, 3] = slices[0].ipp
    if n == 1:
        sp = ref.ds.get("SpacingBetweenSlices") or ref.ds.get("SliceThickness")
        if sp is None or float(sp) <= 0:
            raise VolumeError(f"{ref.path}: a single slice needs SpacingBetweenSlices or SliceThickness for the "
                              "slice axis, and has neither")
        T[:3, 2] = normal * float(sp)
    else:
        gaps = np.diff(dist)
        for a, b, g in zip(slices[:-1], slices[1:], gaps, strict=True):
            if g <= POSITION_ATOL_MM:
                raise VolumeError(f"{b.path}: duplicate slice position: same position along the normal as {a.path} "
                                  f"({float(a.ipp @ normal):.4f} mm)")
        # The smallest gap is the series spacing; gaps that are whole multiples of it are missing slices,
        # any other deviation is inconsistent spacing (blamed on the gap furthest from the median).
        ref_gap = float(np.min(gaps))
        tol = max(POSITION_ATOL_MM, SPACING_RTOL * ref_gap)
        mult = np.rint(gaps / ref_gap)
        if np.all(np.abs(gaps - mult * ref_gap) <= mult * tol):
            for a, b, g, m in zip(slices[:-1], slices[1:], gaps, mult, strict=True):
                if m >= 2:
                    raise VolumeError(f"missing slice: gap of {g:.4f} mm between {a.path} and {b.path} where the "
                                      f"series spacing is {ref_gap:.4f} mm ({int(m) - 1} slice(s) missing)")
        else:
            median = float(np.median(gaps))
            w = int(np.argmax(np.abs(gaps - median)))
            raise VolumeError(f"inconsistent slice spacing: gap of {gaps[w]:.4f} mm between {slices[w].path} and "
                              f"{slices[w + 1].path}; the gaps range from {ref_gap:.4f} to {float(gaps.max()):.4f} mm "
                              f"(median {median:.4f} mm)")
        step = (slices[-1].ipp - slices[0].ipp) / (n - 1)
        for k, s in enumerate(slices):
            off = float(np.linalg.norm(s.ipp - (slices[0].ipp + k * step)))
            if off > tol:
                raise VolumeError(f"{s.path}: inconsistent slice spacing: ImagePositionPatient {s.ipp.tolist()} is "
                                  f"{off:.4f} mm off the line through the other slices' positions")
        T[:3, 2] = step

    planes = [s.pixels() for s in slices]
    rescaled = any(s.slope != 1.0 or s.intercept != 0.0 for s in slices)
    if rescaled:
        array = np.stack([p.astype(np.float32) * np.float32(s.slope) + np.float32(s.intercept)
                          for p, s in zip(planes, slices, strict=True)])
    else:
        array = np.stack(planes)
    first = slices[0].ds
    meta: dict[str, Any] = {
        "paths": [str(s.path) for s in slices],
        "series_uid": ref.series_uid,
        "study_uid": str(first.get("StudyInstanceUID", "")),
        "frame_of_reference_uid": str(first.get("FrameOfReferenceUID", "")),
        "modality": str(first.get("Modality", "")),
        "series_description": str(first.get("SeriesDescription", "")),
        "slice_thickness_mm": float(first.SliceThickness) if first.get("SliceThickness") else None,
        "rescaled": rescaled,
    }
    return array, T, meta


# ---------------------------------------------------------------------------------------------- writing
def _ds(x: float) -> DSfloat:
    return DSfloat(float(x), auto_format=True)


def _quantise(array: np.ndarray) -> tuple[np.ndarray, float, float]:
    """uint16 stored values and (slope, intercept) with ``value = stored · slope + intercept``."""
    a = np.asarray(array)
    if a.dtype == np.bool_:
        a = a.astype(np.uint8)
    if not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
        raise VolumeError(f"cannot write a {a.dtype} volume as DICOM: values must be real numbers")
    if not np.all(np.isfinite(a)):
        raise VolumeError("cannot write a volume with NaN or infinite values as DICOM")
    lo, hi = float(a.min()), float(a.max())
    integral = np.issubdtype(a.dtype, np.integer) or bool(np.all(a == np.round(a)))
    if integral and lo >= 0 and hi <= 65535:
        return a.astype(np.uint16), 1.0, 0.0
    if integral and hi - lo <= 65535:
        return (a.astype(np.float64) - lo).astype(np.uint16), 1.0, lo
    slope = (hi - lo) / 65535.0 if hi > lo else 1.0
    stored = np.clip(np.round((a.astype(np.float64) - lo) / slope), 0, 65535).astype(np.uint16)
    return stored, slope, lo


def write_dicom_series(folder: PathLike, array: np.ndarray, T_patient_voxel: FloatArray, *,
                       series_description: str = "needle-console volume", patient_name: str = "Phantom^Breast",
                       patient_id: str = "PHANTOM", patient_position: str = "HFS",
                       study_uid: str | None = None, series_uid: str | None = None,
                       frame_of_reference_uid: str | None = None, series_number: int = 1,
                       slice_thickness_mm: float | None = None, prefix: str = "slice") -> list[Path]:
    """Write ``array[k, j, i]`` as an MR Image Storage series, one explicit-VR-little-endian file per slice.

    Files are ``{prefix}_{k:04d}.dcm`` in ``folder`` (created; it must be empty or absent). Pixel
    values are uint16; when the data are not integers in 0..65535 a series-wide RescaleSlope and
    RescaleIntercept map them (exact for integer data spanning ≤ 65536 values, else quantised to
    ``(max − min)/65535``). The i and j axes of ``T_patient_voxel`` must be orthogonal (DICOM has one
    row and one column cosine); the slice step may be any vector (it is written as per-slice IPP).
    SliceThickness defaults to the slice spacing. Returns the paths, slice 0 first.
    """
    a = np.asarray(array)
    if a.ndim != 3 or min(a.shape) < 1:
        raise VolumeError(f"cannot write array of shape {a.shape} as a DICOM series: need [k, j, i]")
    T = np.asarray(T_patient_voxel, dtype=np.float64)
    ci, cj, ck = T[:3, 0], T[:3, 1], T[:3, 2]
    sp_i, sp_j = float(np.linalg.norm(ci)), float(np.linalg.norm(cj))
    row_cos, col_cos = ci / sp_i, cj / sp_j
    cos = float(row_cos @ col_cos)
    if abs(cos) > 1e-6:
        raise VolumeError(f"cannot write as DICOM: the i and j axes of T_patient_voxel are not orthogonal "
                          f"(cosine {cos:.3g})")
    normal = np.cross(row_cos, col_cos)
    slice_spacing = abs(float(ck @ normal))
    if slice_spacing <= 0:
        raise VolumeError("cannot write as DICOM: the slice axis lies in the image plane")
    thickness = slice_spacing if slice_thickness_mm is None else float(slice_thickness_mm)
    out_dir = Path(folder)
    if out_dir.exists() and any(out_dir.iterdir()):
        raise VolumeError(f"{out_dir}: folder is not empty; write a series into an empty or new folder")
    out_dir.mkdir(parents=True, exist_ok=True)

    stored, slope, intercept = _quantise(a)
    study_uid = study_uid or generate_uid()
    series_uid = series_uid or generate_uid()
    frame_uid = frame_of_reference_uid or generate_uid()
    now = _dt.datetime.now()
    date, time = now.strftime("%Y%m%d"), now.strftime("%H%M%S.%f")
    iop = [_ds(x) for x in (*row_cos, *col_cos)]
    lo_v, hi_v = float(np.asarray(a).min()), float(np.asarray(a).max())
    paths: list[Path] = []
    for k in range(a.shape[0]):
        ipp = T[:3, 3] + k * ck
        sop_uid = generate_uid()
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = MR_IMAGE_STORAGE
        meta.MediaStorageSOPInstanceUID = sop_uid
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
        ds = Dataset()
        ds.file_meta = meta
        ds.SOPClassUID = MR_IMAGE_STORAGE
        ds.SOPInstanceUID = sop_uid
        ds.ImageType = ["DERIVED", "SECONDARY"]
        ds.StudyDate = ds.SeriesDate = ds.ContentDate = date
        ds.StudyTime = ds.SeriesTime = ds.ContentTime = time
        ds.Modality = "MR"
        ds.Manufacturer = "needle-console"
        ds.PatientName = patient_name
        ds.PatientID = patient_id
        ds.PatientBirthDate = ""
        ds.PatientSex = ""
        ds.PatientPosition = patient_position
        ds.StudyInstanceUID = study_uid
        ds.SeriesInstanceUID = series_uid
        ds.StudyID = "1"
        ds.AccessionNumber = ""
        ds.ReferringPhysicianName = ""
        ds.SeriesNumber = series_number
        ds.SeriesDescription = series_description
        ds.InstanceNumber = k + 1
        ds.FrameOfReferenceUID = frame_uid
        ds.PositionReferenceIndicator = ""
        ds.ScanningSequence = "GR"
        ds.SequenceVariant = "NONE"
        ds.ScanOptions = ""
        ds.MRAcquisitionType = "3D"
        ds.EchoTime = ""
        ds.EchoTrainLength = ""
        ds.ImagePositionPatient = [_ds(x) for x in ipp]
        ds.ImageOrientationPatient = iop
        ds.PixelSpacing = [_ds(sp_j), _ds(sp_i)]  # (row spacing, column spacing)
        ds.SliceThickness = _ds(thickness)
        ds.SpacingBetweenSlices = _ds(slice_spacing)
        ds.SliceLocation = _ds(float(ipp @ normal))  # informative only; readers here never use it
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.Rows, ds.Columns = int(a.shape[1]), int(a.shape[2])
        ds.BitsAllocated = 16
        ds.BitsStored = 16
        ds.HighBit = 15
        ds.PixelRepresentation = 0
        ds.RescaleIntercept = _ds(intercept)
        ds.RescaleSlope = _ds(slope)
        ds.RescaleType = "US"
        ds.WindowCenter = _ds(0.5 * (lo_v + hi_v))
        ds.WindowWidth = _ds(max(hi_v - lo_v, 1.0))
        ds.PixelData = np.ascontiguousarray(stored[k], dtype="<u2").tobytes()
        path = out_dir / f"{prefix}_{k:04d}.dcm"
        ds.save_as(path, enforce_file_format=True)
        paths.append(path)
    return paths
