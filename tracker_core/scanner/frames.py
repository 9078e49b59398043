"""Image frames of the Access-i websocket stream: decoding (client) and encoding (simulator).

Layout (shared/access-i.md, "Image frames"): a JSON text message
``{"service": "product/image", "request": "imageStream", "response": {"value": {"context", "image"}}}``.

Geometry (the client never assumes the simulator's pixel layout):

* ``dicomPcs.position`` is the centre of the first pixel; ``dicomPcs.row`` the direction of increasing
  column index; ``dicomPcs.column`` the direction of increasing row index (patient LPS, ``sag/cor/tra``).
* ``dimensions.voxelSize`` **(ours, documented in docs/access-i-implementation.md)**: ``row`` is the pixel
  extent along ``dicomPcs.row`` (the spacing between columns), ``column`` the extent along
  ``dicomPcs.column`` (the spacing between rows), ``slice`` the slice thickness, all mm.
* ``T_patient_pixel`` maps pixel ``(u, v, w)`` = (column, row, mm off-plane) to patient LPS mm; it is
  checked against ``mrSlicePcs`` (the slice centre and normal) and a frame that disagrees is rejected.
* ``image.rescale`` ``{slope, intercept}`` **(ours)**: physical value = stored × slope + intercept
  (for ``dicom`` the file's RescaleSlope / RescaleIntercept).
"""

from __future__ import annotations

import base64
import binascii
import datetime as dt
import io
import json
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray, GeometryError, SlicePose, transform_points, transform_vectors

from .envelope import _get_ci, dcs, format_acquisition_time, from_pcs, parse_acquisition_time, pcs
from .errors import FrameError, ScannerProtocolError

ImageFormat = Literal["raw16bit", "dicom"]
IMAGE_FORMATS: tuple[str, ...] = ("raw16bit", "dicom")

#: How far from unit length / orthogonal a frame's direction vectors may be.
FRAME_ORTHONORMAL_TOL = 1e-3
#: The largest angle (degrees) allowed between the dicomPcs and mrSlicePcs normals.
FRAME_NORMAL_TOL_DEG = 0.5
#: Stored pixel values use 12 bits, as on the scanner (``rawDataSize.bitsUsed``).
MAX_STORED = 4095


@dataclass(eq=False)
class ScannerFrame:
    """One decoded image frame. Arrays are ``[row, column]``; geometry in patient LPS mm."""

    image: np.ndarray
    """Physical pixel values (float32, rows × columns): stored × slope + intercept."""
    raw: np.ndarray
    """Stored pixel values as sent (uint16, rows × columns)."""
    T_patient_pixel: FloatArray
    """4×4: pixel (u = column, v = row, w = mm along the normal) → patient LPS mm, from ``dicomPcs``."""
    pose: SlicePose
    """The slice plane (centre, normal, phase, read) as the frame reports it (``mrSlicePcs``)."""
    spacing_mm: tuple[float, float]
    """(row spacing, column spacing) in mm, DICOM PixelSpacing order."""
    thickness_mm: float
    acquisition_time: dt.datetime
    """When the slice was acquired, on the scanner's clock."""
    receive_time_s: float
    """When this client had decoded the frame, ``time.time()`` (s since the epoch, this machine's clock)."""
    slice_group_index: int
    instance_number: int
    slice_index: int
    number_of_slices: int | None
    dimension: str
    """``"2D"`` or ``"3D"``."""
    sequence: dict[str, Any]
    """``acquisitionParameters`` (TE, TR, flipAngle, dimension, ...) as sent."""
    format: str
    series_uuid: str = ""
    protocol_name: str = ""
    windowing: tuple[float, float] | None = None
    """(center, width) in stored units, if sent."""
    context: dict[str, Any] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        r, c = self.raw.shape
        return (int(r), int(c))

    @property
    def latency_s(self) -> float:
        """Receive time minus acquisition time (includes any offset between the two clocks)."""
        return self.receive_time_s - self.acquisition_time.timestamp()

    def __repr__(self) -> str:
        return (f"ScannerFrame(group={self.slice_group_index}, instance={self.instance_number}, "
                f"{self.dimension} {self.shape[0]}x{self.shape[1]} {self.format}, {self.pose!r})")


# ---------------------------------------------------------------------------------------------- decoding
def is_image_message(msg: dict[str, Any]) -> bool:
    """True for an image-stream message (``service`` product/image, or ``imageStream`` named anywhere)."""
    service = str(_get_ci(msg, "service") or "").lower()
    request = str(_get_ci(msg, "request") or "").lower()
    return service.endswith("image") or "imagestream" in (service, request)


def _req(d: Any, key: str, where: str, reason: str = "missingField") -> Any:
    if not isinstance(d, dict):
        raise FrameError(reason, f"{where} is not an object")
    v = _get_ci(d, key)
    if v is None:
        raise FrameError(reason, f"missing field {where}.{key}")
    return v


def _num(v: Any, where: str, positive: bool = False) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError) as exc:
        raise FrameError("badField", f"{where} = {v!r:.40} is not a number") from exc
    if not np.isfinite(f) or (positive and f <= 0):
        raise FrameError("badField", f"{where} = {v!r} must be a finite{' positive' if positive else ''} number")
    return f


def _int(v: Any, where: str, minimum: int = 0) -> int:
    f = _num(v, where)
    if f != int(f) or int(f) < minimum:
        raise FrameError("badField", f"{where} = {v!r} must be an integer >= {minimum}")
    return int(f)


def _vec(obj: Any, where: str) -> FloatArray:
    try:
        return from_pcs(obj, where)
    except ScannerProtocolError as exc:
        raise FrameError("brokenGeometry", str(exc)) from exc


def _check_unit_orthogonal(vs: dict[str, FloatArray], where: str) -> None:
    for name, v in vs.items():
        if abs(float(np.linalg.norm(v)) - 1.0) > FRAME_ORTHONORMAL_TOL:
            raise FrameError("brokenGeometry", f"{where}.{name} is not unit length (|v| = {np.linalg.norm(v):.6f})")
    names = list(vs)
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            d = float(vs[names[a]] @ vs[names[b]])
            if abs(d) > FRAME_ORTHONORMAL_TOL:
                raise FrameError("brokenGeometry", f"{where}.{names[a]} and .{names[b]} are not orthogonal "
                                                   f"(dot = {d:.6f})")


def frame_geometry(coordinates: Any, rows: int, cols: int, spacing: tuple[float, float]
                   ) -> tuple[FloatArray, SlicePose]:
    """``T_patient_pixel`` from ``dicomPcs`` and the pose from ``mrSlicePcs``, checked against each other."""
    dp = _req(coordinates, "dicomPcs", "image.coordinates", "brokenGeometry")
    pos = _vec(_req(dp, "position", "dicomPcs", "brokenGeometry"), "dicomPcs.position")
    row = _vec(_req(dp, "row", "dicomPcs", "brokenGeometry"), "dicomPcs.row")
    col = _vec(_req(dp, "column", "dicomPcs", "brokenGeometry"), "dicomPcs.column")
    normal = _vec(_req(dp, "normal", "dicomPcs", "brokenGeometry"), "dicomPcs.normal")
    _check_unit_orthogonal({"row": row, "column": col, "normal": normal}, "dicomPcs")
    if float(np.cross(row, col) @ normal) < 1.0 - FRAME_ORTHONORMAL_TOL:
        raise FrameError("brokenGeometry", "dicomPcs.normal is not row × column")
    row_sp, col_sp = spacing
    T = np.eye(4)
    T[:3, 0] = row * col_sp
    T[:3, 1] = col * row_sp
    T[:3, 2] = np.cross(row, col)
    T[:3, 3] = pos
    centre = transform_points(T, np.array([(cols - 1) / 2.0, (rows - 1) / 2.0, 0.0]))
    mr = _get_ci(coordinates, "mrSlicePcs")
    if mr is None:  # tolerate a scanner that sends only dicomPcs
        try:
            return T, SlicePose.from_dicom(pos, np.concatenate([row, col]), spacing, (rows, cols))
        except GeometryError as exc:
            raise FrameError("brokenGeometry", str(exc)) from exc
    vecs = {k: _vec(_req(mr, k, "mrSlicePcs", "brokenGeometry"), f"mrSlicePcs.{k}")
            for k in ("position", "normal", "phase", "read")}
    _check_unit_orthogonal({k: vecs[k] for k in ("normal", "phase", "read")}, "mrSlicePcs")
    try:
        pose = SlicePose(vecs["position"], vecs["normal"], vecs["phase"], vecs["read"])
    except GeometryError as exc:
        raise FrameError("brokenGeometry", f"mrSlicePcs: {exc}") from exc
    cosang = abs(float(pose.normal @ T[:3, 2]))
    if cosang < np.cos(np.deg2rad(FRAME_NORMAL_TOL_DEG)):
        ang = float(np.degrees(np.arccos(min(1.0, cosang))))
        raise FrameError("geometryMismatch", f"dicomPcs and mrSlicePcs normals differ by {ang:.2f} deg")
    off = float(np.linalg.norm(centre - pose.position))
    tol = float(np.hypot(row_sp, col_sp))  # one pixel diagonal: tolerant of half-pixel centre conventions
    if off > tol:
        raise FrameError("geometryMismatch", f"image centre from dicomPcs is {off:.2f} mm from mrSlicePcs.position "
                                             f"(tolerance {tol:.2f} mm)")
    return T, pose


def decode_frame(message: str | bytes | dict[str, Any], tz: dt.tzinfo = dt.UTC) -> ScannerFrame:
    """Decode one image message into a ``ScannerFrame``; raise ``FrameError(reason, message)`` if unusable.

    ``reason`` is one of ``malformedJson``, ``notImage``, ``missingField``, ``badField``, ``badBase64``,
    ``wrongSize``, ``unknownFormat``, ``badDicom``, ``brokenGeometry``, ``geometryMismatch``.
    """
    if isinstance(message, dict):
        msg = message
    else:
        try:
            msg = json.loads(message)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise FrameError("malformedJson", f"not valid JSON ({exc})") from exc
        if not isinstance(msg, dict):
            raise FrameError("malformedJson", f"top level is {type(msg).__name__}, expected an object")
    if not is_image_message(msg):
        raise FrameError("notImage", f"service {msg.get('service')!r} is not the image stream")
    resp = _req(msg, "response", "message")
    value = _req(resp, "value", "response")
    image = _req(value, "image", "response.value")
    context = _get_ci(value, "context") or {}
    fmt = str(_req(image, "format", "image")).lower()
    dims = _req(image, "dimensions", "image")
    rows = _int(_req(dims, "rows", "dimensions"), "dimensions.rows", 1)
    cols = _int(_req(dims, "columns", "dimensions"), "dimensions.columns", 1)
    vs = _req(dims, "voxelSize", "dimensions")
    col_sp = _num(_req(vs, "row", "voxelSize"), "voxelSize.row", positive=True)
    row_sp = _num(_req(vs, "column", "voxelSize"), "voxelSize.column", positive=True)
    thick = _num(_get_ci(vs, "slice") or 0.0, "voxelSize.slice")
    acq = _req(image, "acquisition", "image")
    data_b64 = _req(image, "data", "image")
    if not isinstance(data_b64, str):
        raise FrameError("badBase64", "image.data is not a base64 string")
    try:
        data = base64.b64decode(data_b64, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise FrameError("badBase64", f"image.data is not valid base64 ({exc})") from exc
    slope, intercept = 1.0, 0.0
    resc = _get_ci(image, "rescale")
    if isinstance(resc, dict):
        slope = _num(_get_ci(resc, "slope") if _get_ci(resc, "slope") is not None else 1.0, "rescale.slope")
        intercept = _num(_get_ci(resc, "intercept") or 0.0, "rescale.intercept")
    if fmt == "raw16bit":
        if len(data) != rows * cols * 2:
            raise FrameError("wrongSize", f"raw16bit data has {len(data)} bytes, expected rows × columns × 2 = "
                                          f"{rows} × {cols} × 2 = {rows * cols * 2}")
        raw = np.frombuffer(data, dtype="<u2").reshape(rows, cols).astype(np.uint16)
    elif fmt == "dicom":
        raw, slope, intercept = _decode_dicom_pixels(data, rows, cols, (row_sp, col_sp), image)
    else:
        raise FrameError("unknownFormat", f"image.format {fmt!r} is not raw16bit or dicom")
    coords = _req(image, "coordinates", "image", "brokenGeometry")
    T, pose = frame_geometry(coords, rows, cols, (row_sp, col_sp))
    date = _req(acq, "date", "acquisition")
    atime = _req(acq, "time", "acquisition")
    try:
        acq_time = parse_acquisition_time(str(date), str(atime), tz)
    except ScannerProtocolError as exc:
        raise FrameError("badField", str(exc)) from exc
    params = _get_ci(acq, "acquisitionParameters") or {}
    if not isinstance(params, dict):
        raise FrameError("badField", "acquisition.acquisitionParameters is not an object")
    dimension = str(_get_ci(params, "dimension") or _get_ci(acq, "dimension") or "2D").upper()
    n_slices_v = _get_ci(acq, "numberOfSlices")
    win = _get_ci(image, "windowing")
    windowing = None
    if isinstance(win, dict) and _get_ci(win, "center") is not None and _get_ci(win, "width") is not None:
        windowing = (_num(_get_ci(win, "center"), "windowing.center"), _num(_get_ci(win, "width"), "windowing.width"))
    general = _get_ci(context, "general") if isinstance(context, dict) else None
    general = general if isinstance(general, dict) else {}
    img = raw.astype(np.float32) * np.float32(slope) + np.float32(intercept)
    return ScannerFrame(
        image=img, raw=raw, T_patient_pixel=T, pose=pose, spacing_mm=(row_sp, col_sp), thickness_mm=thick,
        acquisition_time=acq_time, receive_time_s=time.time(),
        slice_group_index=_int(_get_ci(acq, "sliceGroupIndex") or 0, "acquisition.sliceGroupIndex"),
        instance_number=_int(_get_ci(acq, "instanceNumber") or 0, "acquisition.instanceNumber"),
        slice_index=_int(_get_ci(acq, "sliceIndex") or 0, "acquisition.sliceIndex"),
        number_of_slices=None if n_slices_v is None else _int(n_slices_v, "acquisition.numberOfSlices", 1),
        dimension=dimension, sequence=dict(params), format=fmt,
        series_uuid=str(_get_ci(general, "seriesUUID") or ""),
        protocol_name=str(_get_ci(general, "protocolName") or ""),
        windowing=windowing, context=context if isinstance(context, dict) else {},
    )


def _decode_dicom_pixels(data: bytes, rows: int, cols: int, spacing: tuple[float, float], image: dict[str, Any]
                         ) -> tuple[np.ndarray, float, float]:
    import pydicom
    from pydicom.errors import InvalidDicomError

    try:
        ds = pydicom.dcmread(io.BytesIO(data))
        arr = ds.pixel_array
    except (InvalidDicomError, AttributeError, KeyError, ValueError, TypeError, EOFError) as exc:
        raise FrameError("badDicom", f"image.data is not a readable DICOM file ({exc})") from exc
    if arr.ndim != 2 or arr.shape != (rows, cols):
        raise FrameError("wrongSize", f"DICOM pixel data is {arr.shape}, dimensions say {rows} × {cols}")
    ps = [float(x) for x in getattr(ds, "PixelSpacing", [])]
    if len(ps) == 2 and not np.allclose(ps, spacing, atol=1e-4):
        raise FrameError("geometryMismatch", f"DICOM PixelSpacing {ps} differs from voxelSize {list(spacing)}")
    ipp = getattr(ds, "ImagePositionPatient", None)
    dp = _get_ci(_get_ci(image, "coordinates") or {}, "dicomPcs")
    if ipp is not None and isinstance(dp, dict) and _get_ci(dp, "position") is not None:
        if not np.allclose([float(x) for x in ipp], _vec(_get_ci(dp, "position"), "dicomPcs.position"), atol=1e-3):
            raise FrameError("geometryMismatch", "DICOM ImagePositionPatient differs from dicomPcs.position")
    slope = float(getattr(ds, "RescaleSlope", 1.0))
    intercept = float(getattr(ds, "RescaleIntercept", 0.0))
    return np.asarray(arr, dtype=np.uint16), slope, intercept


# ---------------------------------------------------------------------------------------------- encoding
@dataclass(frozen=True)
class Quantisation:
    """Float → stored uint16: ``stored = round((value − intercept) / slope)``, clipped to 0..4095."""

    slope: float
    intercept: float

    @classmethod
    def for_range(cls, lo: float, hi: float) -> Quantisation:
        lo, hi = float(lo), float(hi)
        span = hi - lo if hi > lo else 1.0
        return cls(slope=span / MAX_STORED, intercept=lo)

    def quantise(self, image: ArrayLike) -> np.ndarray:
        a = (np.asarray(image, dtype=np.float64) - self.intercept) / self.slope
        return np.clip(np.rint(a), 0, MAX_STORED).astype(np.uint16)


def _slice_dict(position: FloatArray, normal: FloatArray, phase: FloatArray, read: FloatArray,
                T_device_patient: FloatArray | None) -> tuple[dict[str, Any], dict[str, Any]]:
    p = {"position": pcs(position), "normal": pcs(normal), "phase": pcs(phase), "read": pcs(read)}
    Td = np.diag([1.0, -1.0, -1.0, 1.0]) if T_device_patient is None else T_device_patient
    d = {"position": dcs(transform_points(Td, position)), "normal": dcs(transform_vectors(Td, normal)),
         "phase": dcs(transform_vectors(Td, phase)), "read": dcs(transform_vectors(Td, read))}
    return p, d


def encode_frame(*, stored: np.ndarray, quant: Quantisation, pose: SlicePose, spacing_mm: tuple[float, float],
                 thickness_mm: float, acquisition_time: dt.datetime, instance_number: int, slice_index: int,
                 slice_group_index: int, acquisition_parameters: dict[str, Any], fmt: str,
                 series_uuid: str, protocol_name: str, sequence_name: str, frame_of_reference: str,
                 field_strength_T: float, number_of_slices: int | None = None,
                 T_device_patient: FloatArray | None = None) -> str:
    """The JSON text of one image message (the simulator's side). ``stored`` is ``rows × columns`` uint16.

    Image axes follow ``pose``: columns along ``phase``, rows along ``read`` (a client must not rely on it).
    """
    rows, cols = stored.shape
    T = pose.T_patient_pixel((rows, cols), spacing_mm)
    row_sp, col_sp = spacing_mm
    date, tstr = format_acquisition_time(acquisition_time)
    mr_p, mr_d = _slice_dict(pose.position, pose.normal, pose.phase, pose.read, T_device_patient)
    if fmt == "raw16bit":
        data = np.ascontiguousarray(stored, dtype="<u2").tobytes()
    elif fmt == "dicom":
        data = encode_dicom(stored=stored, quant=quant, T_patient_pixel=T, pose=pose, spacing_mm=spacing_mm,
                            thickness_mm=thickness_mm, acquisition_time=acquisition_time,
                            instance_number=instance_number, series_uuid=series_uuid, protocol_name=protocol_name,
                            frame_of_reference=frame_of_reference, field_strength_T=field_strength_T)
    else:
        raise ValueError(f"image format {fmt!r} is not one of {IMAGE_FORMATS}")
    lo, hi = (float(stored.min()), float(stored.max())) if stored.size else (0.0, 1.0)
    acquisition: dict[str, Any] = {
        "date": date, "time": tstr, "type": ["ORIGINAL"], "instanceNumber": int(instance_number),
        "sliceIndex": int(slice_index), "sliceGroupIndex": int(slice_group_index),
        "acquisitionParameters": dict(acquisition_parameters),
    }
    if number_of_slices is not None:
        acquisition["numberOfSlices"] = int(number_of_slices)
    value = {
        "context": {
            "system": {"manufacturer": "SIMULATED", "manufacturerModel": "needle-console simulated scanner",
                       "magneticFieldStrength": float(field_strength_T)},
            "general": {"frameOfReference": frame_of_reference, "protocolName": protocol_name,
                        "sequenceName": sequence_name, "seriesName": protocol_name, "seriesUUID": series_uuid},
        },
        "image": {
            "format": fmt,
            "data": base64.b64encode(data).decode("ascii"),
            "acquisition": acquisition,
            "dimensions": {"columns": int(cols), "rows": int(rows),
                           "voxelSize": {"column": float(row_sp), "row": float(col_sp), "slice": float(thickness_mm)},
                           "rawDataSize": {"bitsAllocated": 16, "bitsUsed": 12}},
            "coordinates": {
                "inplanePhaseEncodingDirection": "ROW",
                "mrSlicePcs": mr_p, "mrSliceDcs": mr_d,
                "dicomPcs": {"position": pcs(T[:3, 3]), "normal": pcs(pose.normal), "row": pcs(pose.phase),
                             "column": pcs(pose.read)},
            },
            "windowing": {"center": (lo + hi) / 2.0, "width": max(hi - lo, 1.0),
                          "minPixelValue": lo, "maxPixelValue": hi},
            "rescale": {"slope": quant.slope, "intercept": quant.intercept},
        },
    }
    return json.dumps({"service": "product/image", "request": "imageStream", "response": {"value": value}})


def encode_dicom(*, stored: np.ndarray, quant: Quantisation, T_patient_pixel: FloatArray, pose: SlicePose,
                 spacing_mm: tuple[float, float], thickness_mm: float, acquisition_time: dt.datetime,
                 instance_number: int, series_uuid: str, protocol_name: str, frame_of_reference: str,
                 field_strength_T: float) -> bytes:
    """A whole MR Image Storage DICOM file (explicit VR little endian) for one slice."""
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import UID, ExplicitVRLittleEndian, generate_uid

    sop_class = UID("1.2.840.10008.5.1.4.1.1.4")
    sop_uid = generate_uid()
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = sop_uid
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = sop_class
    ds.SOPInstanceUID = sop_uid
    ds.Modality = "MR"
    ds.Manufacturer = "SIMULATED"
    ds.MagneticFieldStrength = float(field_strength_T)
    ds.SeriesInstanceUID = _uid_from(series_uuid)
    ds.StudyInstanceUID = _uid_from("study-" + series_uuid)
    ds.FrameOfReferenceUID = _uid_from(frame_of_reference)
    ds.ProtocolName = protocol_name[:64]
    date, tstr = format_acquisition_time(acquisition_time)
    ds.AcquisitionDate = date
    ds.AcquisitionTime = tstr
    ds.InstanceNumber = int(instance_number)
    rows, cols = stored.shape
    ds.Rows, ds.Columns = int(rows), int(cols)
    ds.PixelSpacing = [f"{spacing_mm[0]:.6g}", f"{spacing_mm[1]:.6g}"]
    ds.SliceThickness = f"{thickness_mm:.6g}"
    ds.ImagePositionPatient = [f"{x:.6f}" for x in T_patient_pixel[:3, 3]]
    ds.ImageOrientationPatient = [f"{x:.8f}" for x in np.concatenate([pose.phase, pose.read])]
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 12, 11, 0
    ds.RescaleSlope = f"{quant.slope:.10g}"
    ds.RescaleIntercept = f"{quant.intercept:.10g}"
    ds.PixelData = np.ascontiguousarray(stored, dtype="<u2").tobytes()
    buf = io.BytesIO()
    ds.save_as(buf, enforce_file_format=True)
    return buf.getvalue()


def _uid_from(text: str) -> str:
    """A deterministic DICOM UID (2.25.<uuid as integer>) from any text."""
    return "2.25." + str(uuid.uuid5(uuid.NAMESPACE_OID, text).int)
