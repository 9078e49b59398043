"""Reading the C-arm geometry tags and pixels of XA / XRF DICOM images (classic and enhanced).

Tags (checked against pydicom's dictionary, see /work/shared/notes/robots-and-fluoro.md §3.1):
DistanceSourceToDetector (0018,1110) = SID; DistanceSourceToIsocenter (0018,9402, enhanced, preferred)
or DistanceSourceToPatient (0018,1111) = SOD; PositionerPrimaryAngle (0018,1510) /
PositionerSecondaryAngle (0018,1511), or the enhanced PositionerIsocenterPrimaryAngle (0018,9463) /
…SecondaryAngle (0018,9464); ImagerPixelSpacing (0018,1164); Rows (0028,0010); Columns (0028,0011);
PatientOrientation (0020,0020) for flips.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tracker_core.geometry import FloatArray

from .errors import CArmGeometryError

_SEARCH_SEQUENCES = (
    "SharedFunctionalGroupsSequence",
    "PerFrameFunctionalGroupsSequence",
    "XRayGeometrySequence",
    "PositionerPositionSequence",
    "IsocenterReferenceSystemSequence",
    "XAXRFFrameCharacteristicsSequence",
    "FrameDetectorParametersSequence",
    "PixelMeasuresSequence",
)


@dataclass(frozen=True)
class CArmTags:
    """The geometry values of one image, with where each came from."""

    sid_mm: float
    sod_mm: float
    primary_deg: float
    secondary_deg: float
    pixel_spacing_mm: tuple[float, float]
    """ImagerPixelSpacing (row, column) mm at the detector."""
    rows: int
    columns: int
    patient_orientation: tuple[str, str] | None
    """(direction of increasing column, direction of increasing row), e.g. ("L", "F"); None if absent."""
    source: str
    notes: tuple[str, ...] = field(default_factory=tuple)


def _dataset(ds_or_path: Any) -> tuple[Any, str]:
    import pydicom

    if isinstance(ds_or_path, (str, os.PathLike)):
        path = os.fspath(ds_or_path)
        try:
            return pydicom.dcmread(path), os.path.basename(path)
        except FileNotFoundError as exc:
            raise CArmGeometryError(f"{path}: no such file") from exc
        except Exception as exc:  # pydicom raises InvalidDicomError and friends
            raise CArmGeometryError(f"{path}: not a readable DICOM file ({exc})") from exc
    if isinstance(ds_or_path, pydicom.Dataset):
        name = str(getattr(ds_or_path, "filename", "") or getattr(ds_or_path, "SOPInstanceUID", "") or "dataset")
        return ds_or_path, os.path.basename(name)
    raise CArmGeometryError(f"expected a DICOM path or pydicom Dataset, got {type(ds_or_path).__name__}")


def _find(ds: Any, keyword: str, depth: int = 0) -> Any:
    """First value of ``keyword`` at the top level or inside the functional-group sequences (depth ≤ 4)."""
    if keyword in ds and ds[keyword].value not in (None, ""):
        return ds[keyword].value
    if depth >= 4:
        return None
    for seq in _SEARCH_SEQUENCES:
        if seq in ds and ds[seq].value:
            items = ds[seq].value
            for item in items[:1]:  # the first frame describes a single-frame or static geometry
                val = _find(item, keyword, depth + 1)
                if val is not None:
                    return val
    return None


def _number(ds: Any, keywords: tuple[str, ...], tag_names: str, source: str) -> tuple[float, str]:
    for kw in keywords:
        val = _find(ds, kw)
        if val is None:
            continue
        if isinstance(val, (list, tuple)) or (hasattr(val, "__len__") and not isinstance(val, str)):
            val = next(iter(val), None)
        try:
            f = float(val)
        except (TypeError, ValueError) as exc:
            raise CArmGeometryError(f"{source}: {kw} is {val!r}, not a number") from exc
        if not math.isfinite(f):
            raise CArmGeometryError(f"{source}: {kw} is {val!r}, not finite")
        return f, kw
    raise CArmGeometryError(f"{source}: missing {tag_names}; cannot build the C-arm projection")


def read_carm_tags(ds_or_path: Any) -> CArmTags:
    """Read and validate the geometry tags of one image; errors name the file and the tag."""
    ds, source = _dataset(ds_or_path)
    notes: list[str] = []
    modality = str(getattr(ds, "Modality", "") or "")
    if modality and modality not in ("XA", "RF", "DX", "CR"):
        notes.append(f"Modality {modality} is not XA/RF")
    sid, _ = _number(ds, ("DistanceSourceToDetector",), "DistanceSourceToDetector (0018,1110)", source)
    sod, sod_kw = _number(
        ds,
        ("DistanceSourceToIsocenter", "DistanceSourceToPatient"),
        "DistanceSourceToPatient (0018,1111) / DistanceSourceToIsocenter (0018,9402)",
        source,
    )
    if sod_kw == "DistanceSourceToPatient":
        notes.append("SOD from DistanceSourceToPatient (0018,1111), taken as source-to-isocentre")
    prim, prim_kw = _number(
        ds, ("PositionerPrimaryAngle", "PositionerIsocenterPrimaryAngle"), "PositionerPrimaryAngle (0018,1510)", source
    )
    sec, _ = _number(
        ds,
        ("PositionerSecondaryAngle", "PositionerIsocenterSecondaryAngle"),
        "PositionerSecondaryAngle (0018,1511)",
        source,
    )
    if prim_kw == "PositionerIsocenterPrimaryAngle":
        notes.append(
            "angles from the isocentre reference system (assumes a supine, head-first patient, table unrotated)"
        )
    ips = _find(ds, "ImagerPixelSpacing")
    if ips is None:
        raise CArmGeometryError(f"{source}: missing ImagerPixelSpacing (0018,1164); cannot build the C-arm projection")
    try:
        sp = tuple(float(x) for x in ips)
    except (TypeError, ValueError) as exc:
        raise CArmGeometryError(f"{source}: ImagerPixelSpacing is {ips!r}, not two numbers") from exc
    if len(sp) != 2 or not all(math.isfinite(x) and x > 0 for x in sp):
        raise CArmGeometryError(f"{source}: ImagerPixelSpacing must be two positive mm values, got {list(sp)}")
    rows = _find(ds, "Rows")
    cols = _find(ds, "Columns")
    if rows is None or cols is None:
        raise CArmGeometryError(f"{source}: missing Rows (0028,0010) / Columns (0028,0011)")
    po_val = _find(ds, "PatientOrientation")
    po: tuple[str, str] | None = None
    if po_val is not None:
        parts = [str(x) for x in (po_val if not isinstance(po_val, str) else po_val.split("\\"))]
        if len(parts) != 2 or not all(parts):
            raise CArmGeometryError(f"{source}: PatientOrientation must have two codes (e.g. L\\F), got {po_val!r}")
        po = (parts[0], parts[1])
    return CArmTags(
        sid_mm=sid,
        sod_mm=sod,
        primary_deg=prim,
        secondary_deg=sec,
        pixel_spacing_mm=(sp[0], sp[1]),
        rows=int(rows),
        columns=int(cols),
        patient_orientation=po,
        source=source,
        notes=tuple(notes),
    )


def read_intensity(ds_or_path: Any) -> FloatArray:
    """Pixel data as float intensity, ``[row, column]``, with MONOCHROME2 polarity (attenuating = dark).

    Applies RescaleSlope/Intercept; a MONOCHROME1 image is inverted. Multi-frame: the first frame.
    """
    ds, source = _dataset(ds_or_path)
    try:
        arr = np.asarray(ds.pixel_array, dtype=np.float64)
    except Exception as exc:
        raise CArmGeometryError(f"{source}: pixel data unreadable ({exc})") from exc
    if arr.ndim == 3:
        arr = arr[0]
    if arr.ndim != 2:
        raise CArmGeometryError(f"{source}: expected a 2D image, pixel data has shape {arr.shape}")
    rows, cols = int(ds.Rows), int(ds.Columns)
    if arr.shape != (rows, cols):
        raise CArmGeometryError(f"{source}: pixel data shape {arr.shape} disagrees with Rows x Columns {rows}x{cols}")
    slope = float(getattr(ds, "RescaleSlope", 1.0) or 1.0)
    inter = float(getattr(ds, "RescaleIntercept", 0.0) or 0.0)
    arr = arr * slope + inter
    if str(getattr(ds, "PhotometricInterpretation", "MONOCHROME2")) == "MONOCHROME1":
        arr = float(arr.max()) - arr
    return arr
