"""C-arm projection geometry from DICOM XA / XRF tags (docs/fluoro.md).

Frames
------
``patient``  DICOM LPS in mm with its origin at the C-arm isocentre (classic XA carries no table
             position, so the isocentre is the only fixed point two views share). For a supine
             head-first patient the positioner axes coincide with LPS (DICOM C.8.7.5).
``camera``   origin at the X-ray source (focal spot); +z along the central ray towards the detector;
             +x along increasing detector column and +y along increasing detector row *as seen from the
             source before any display flip*. Rigid, so ``T_camera_patient`` is a rotation + translation.
``pixel``    (u, v) = (column, row) of the stored image, centre of the first pixel = (0, 0).

Angles (DICOM C.8.7.5): primary angle α in the transaxial plane, 0° = detector anterior of the chest
(AP view: source under the table), +90° = LAO (detector at the patient's left), −90° = RAO; secondary
angle β in the sagittal plane, +90° = cranial. The unit vector from isocentre to detector is
``d = (sin α cos β, −cos α cos β, sin β)`` (LPS). At α = β = 0 the unflipped image seen from the source
has columns towards patient right (−x) and rows towards the feet (−z); ``PatientOrientation`` (0020,0020)
decides whether the stored image is mirrored relative to that.

The projection is a pinhole: ``P = K [R | t]`` with ``K = [[±SID/dx, 0, cx], [0, ±SID/dy, cy], [0, 0, 1]]``,
``dx, dy`` the ImagerPixelSpacing at the detector (column, row), the principal point at the detector
centre unless given, and the sign negative for a flipped axis.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray, check_transform, invert_transform

from .errors import CArmGeometryError

_LETTER_VECTORS: dict[str, tuple[float, float, float]] = {
    "L": (1.0, 0.0, 0.0),
    "R": (-1.0, 0.0, 0.0),
    "P": (0.0, 1.0, 0.0),
    "A": (0.0, -1.0, 0.0),
    "H": (0.0, 0.0, 1.0),
    "F": (0.0, 0.0, -1.0),
}


def _rz(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def carm_axes(primary_deg: float, secondary_deg: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Unflipped detector axes in LPS for positioner angles (degrees): ``(u, v, d)``.

    ``u`` = increasing column, ``v`` = increasing row (as seen from the source), ``d`` = isocentre → detector.
    Right-handed: ``u × v = d``. ``R = Rz(α)·Rx(−β)`` applied to the AP axes ``u0 = −x, v0 = −z, d0 = −y``.
    """
    R = _rz(math.radians(primary_deg)) @ _rx(-math.radians(secondary_deg))
    u = R @ np.array([-1.0, 0.0, 0.0])
    v = R @ np.array([0.0, 0.0, -1.0])
    d = R @ np.array([0.0, -1.0, 0.0])
    return u, v, d


def orientation_vector(code: str) -> FloatArray:
    """Unit LPS direction of a DICOM anatomical orientation code such as ``"L"``, ``"LP"`` or ``"FR"``."""
    code = code.strip().upper()
    if not code or any(c not in _LETTER_VECTORS for c in code):
        raise CArmGeometryError(f"PatientOrientation: {code!r} is not an anatomical code of L/R/A/P/H/F letters")
    v = np.sum([_LETTER_VECTORS[c] for c in code], axis=0).astype(np.float64)
    n = float(np.linalg.norm(v))
    if n < 1e-9:
        raise CArmGeometryError(f"PatientOrientation: {code!r} has opposite letters that cancel")
    return np.asarray(v / n, dtype=np.float64)


@dataclass(frozen=True)
class CArmProjection:
    """One C-arm image's projection: intrinsics ``K`` and the rigid pose ``T_camera_patient``.

    Build it with :meth:`from_angles` or :meth:`from_dicom`; refine it with :meth:`with_pose`.
    """

    K: FloatArray
    """3×3 intrinsics in pixels (negative focal entry = flipped image axis)."""
    T_camera_patient: FloatArray
    """Maps patient LPS mm (isocentre origin) into the camera frame (source origin, +z central ray)."""
    rows: int
    """Image height in pixels (DICOM Rows)."""
    columns: int
    """Image width in pixels (DICOM Columns)."""
    sid_mm: float
    """Source-to-detector distance in mm (DistanceSourceToDetector)."""
    sod_mm: float
    """Nominal source-to-isocentre distance in mm from the tags (the refined pose may differ)."""
    primary_deg: float = 0.0
    """PositionerPrimaryAngle the geometry was built from (degrees; +90 = LAO)."""
    secondary_deg: float = 0.0
    """PositionerSecondaryAngle (degrees; +90 = cranial)."""
    pixel_spacing_mm: tuple[float, float] = (1.0, 1.0)
    """ImagerPixelSpacing at the detector: (row spacing dy, column spacing dx) in mm, DICOM order."""
    flip_columns: bool = False
    """The stored image is mirrored left-right relative to the view from the source."""
    flip_rows: bool = False
    """The stored image is mirrored top-bottom relative to the view from the source."""
    source: str = ""
    """Where it came from (file name) for messages."""
    notes: tuple[str, ...] = field(default_factory=tuple)
    """Assumptions made while reading the tags (e.g. no PatientOrientation: no flip assumed)."""

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or abs(K[0, 0]) < 1e-9 or abs(K[1, 1]) < 1e-9:
            raise CArmGeometryError(f"{self.source or 'projection'}: K must be a finite 3x3 with non-zero focal")
        object.__setattr__(self, "K", K)
        object.__setattr__(
            self,
            "T_camera_patient",
            check_transform(self.T_camera_patient, f"{self.source or 'projection'}: T_camera_patient"),
        )

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_angles(
        cls,
        *,
        sid_mm: float,
        sod_mm: float,
        primary_deg: float,
        secondary_deg: float,
        pixel_spacing_mm: Sequence[float],
        rows: int,
        columns: int,
        flip_columns: bool = False,
        flip_rows: bool = False,
        isocenter_patient: ArrayLike = (0.0, 0.0, 0.0),
        principal_point_px: Sequence[float] | None = None,
        source: str = "",
        notes: Iterable[str] = (),
    ) -> CArmProjection:
        """Isocentric C-arm: source at ``iso − SOD·d``, detector centre at ``iso + (SID − SOD)·d``.

        ``pixel_spacing_mm`` is (row spacing, column spacing) at the detector as in ImagerPixelSpacing.
        ``principal_point_px`` = (u, v) where the central ray meets the stored image; default the centre.
        """
        where = source or "C-arm geometry"
        vals = {"DistanceSourceToDetector": sid_mm, "DistanceSourceToPatient": sod_mm}
        for name, val in vals.items():
            if not (math.isfinite(val) and val > 0):
                raise CArmGeometryError(f"{where}: {name} must be a positive number of mm, got {val!r}")
        if sod_mm >= sid_mm:
            raise CArmGeometryError(
                f"{where}: source-to-isocentre {sod_mm} mm must be shorter than source-to-detector {sid_mm} mm"
            )
        if not (math.isfinite(primary_deg) and -180.0 <= primary_deg <= 180.0):
            raise CArmGeometryError(f"{where}: PositionerPrimaryAngle {primary_deg!r} outside -180..180 degrees")
        if not (math.isfinite(secondary_deg) and -90.0 <= secondary_deg <= 90.0):
            raise CArmGeometryError(f"{where}: PositionerSecondaryAngle {secondary_deg!r} outside -90..90 degrees")
        sp = [float(x) for x in pixel_spacing_mm]
        if len(sp) != 2 or not all(math.isfinite(x) and x > 0 for x in sp):
            raise CArmGeometryError(
                f"{where}: ImagerPixelSpacing must be two positive mm values, got {pixel_spacing_mm!r}"
            )
        if int(rows) <= 0 or int(columns) <= 0:
            raise CArmGeometryError(f"{where}: Rows/Columns must be positive, got {rows}x{columns}")
        dy, dx = sp
        u, v, d = carm_axes(primary_deg, secondary_deg)
        iso = np.asarray(isocenter_patient, dtype=np.float64).reshape(3)
        S = iso - sod_mm * d
        R_cp = np.stack([u, v, d])
        T = np.eye(4)
        T[:3, :3] = R_cp
        T[:3, 3] = -R_cp @ S
        if principal_point_px is None:
            cx, cy = (columns - 1) / 2.0, (rows - 1) / 2.0
        else:
            cx, cy = (float(principal_point_px[0]), float(principal_point_px[1]))
        fx = (-1.0 if flip_columns else 1.0) * sid_mm / dx
        fy = (-1.0 if flip_rows else 1.0) * sid_mm / dy
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        return cls(
            K=K,
            T_camera_patient=T,
            rows=int(rows),
            columns=int(columns),
            sid_mm=float(sid_mm),
            sod_mm=float(sod_mm),
            primary_deg=float(primary_deg),
            secondary_deg=float(secondary_deg),
            pixel_spacing_mm=(dy, dx),
            flip_columns=flip_columns,
            flip_rows=flip_rows,
            source=source,
            notes=tuple(notes),
        )

    @classmethod
    def from_dicom(cls, ds_or_path: Any) -> CArmProjection:
        """Projection of one XA / XRF image (a path or a pydicom ``Dataset``). See :func:`read_carm_tags`."""
        from .dicom_tags import read_carm_tags

        tags = read_carm_tags(ds_or_path)
        u, v, _ = carm_axes(tags.primary_deg, tags.secondary_deg)
        flip_c, flip_r, notes = False, False, list(tags.notes)
        if tags.patient_orientation is not None:
            col_code, row_code = tags.patient_orientation
            flip_c = _needs_flip(u, col_code, tags.source, "columns")
            flip_r = _needs_flip(v, row_code, tags.source, "rows")
        else:
            notes.append("no PatientOrientation (0020,0020): image assumed as seen from the source (no flip)")
        return cls.from_angles(
            sid_mm=tags.sid_mm,
            sod_mm=tags.sod_mm,
            primary_deg=tags.primary_deg,
            secondary_deg=tags.secondary_deg,
            pixel_spacing_mm=tags.pixel_spacing_mm,
            rows=tags.rows,
            columns=tags.columns,
            flip_columns=flip_c,
            flip_rows=flip_r,
            source=tags.source,
            notes=notes,
        )

    def with_pose(self, T_camera_patient: ArrayLike) -> CArmProjection:
        """The same intrinsics at another pose (used by the Levenberg-Marquardt refinement)."""
        return replace(self, T_camera_patient=check_transform(T_camera_patient, "T_camera_patient"))

    # ------------------------------------------------------------------ properties
    @property
    def P(self) -> FloatArray:
        """3×4 projection matrix, pixel (u, v, 1) ~ P · (x, y, z, 1) in patient mm."""
        out: FloatArray = self.K @ self.T_camera_patient[:3, :]
        return out

    @property
    def T_patient_camera(self) -> FloatArray:
        return invert_transform(self.T_camera_patient, "T_camera_patient")

    @property
    def source_patient(self) -> FloatArray:
        """X-ray focal spot in patient mm."""
        return np.asarray(self.T_patient_camera[:3, 3], dtype=np.float64)

    @property
    def central_ray_patient(self) -> FloatArray:
        """Unit direction source → detector in patient LPS."""
        return np.asarray(self.T_camera_patient[2, :3], dtype=np.float64)

    @property
    def image_shape(self) -> tuple[int, int]:
        return (self.rows, self.columns)

    # ------------------------------------------------------------------ projection
    def to_camera(self, points_patient: ArrayLike) -> FloatArray:
        P = np.atleast_2d(np.asarray(points_patient, dtype=np.float64))
        out: FloatArray = P @ self.T_camera_patient[:3, :3].T + self.T_camera_patient[:3, 3]
        return out

    def depth_mm(self, points_patient: ArrayLike) -> FloatArray:
        """Distance along the central ray from the source (camera z), mm. ≤ 0 means behind the source."""
        return np.asarray(self.to_camera(points_patient)[:, 2], dtype=np.float64)

    def magnification(self, points_patient: ArrayLike) -> FloatArray:
        """Geometric magnification SID / depth of each point (1.0 at the detector)."""
        return self.sid_mm / self.depth_mm(points_patient)

    def project(self, points_patient: ArrayLike) -> FloatArray:
        """Pixel (u, v) = (column, row) of points ``(N, 3)`` → ``(N, 2)``; NaN at or behind the source."""
        Xc = self.to_camera(points_patient)
        z = Xc[:, 2]
        out = np.full((Xc.shape[0], 2), np.nan)
        ok = z > 1e-6
        h = Xc[ok] @ self.K.T
        out[ok] = h[:, :2] / h[:, 2:3]
        return out

    def rays(self, pixels: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Back-projection lines: ``(origin (3,), unit directions (N, 3))`` in patient mm, from the source."""
        px = np.atleast_2d(np.asarray(pixels, dtype=np.float64))
        if px.shape[-1] != 2:
            raise ValueError(f"pixels must be (N, 2) (u, v), got shape {px.shape}")
        h = np.column_stack([px, np.ones(len(px))])
        dc = h @ np.linalg.inv(self.K).T
        dp = dc @ self.T_camera_patient[:3, :3]  # R^T applied to row vectors
        dp /= np.linalg.norm(dp, axis=1, keepdims=True)
        return self.source_patient, np.asarray(dp, dtype=np.float64)

    def pixel_size_at_mm(self, points_patient: ArrayLike) -> FloatArray:
        """Size in mm of one detector column at each point's depth (column spacing / magnification)."""
        return self.pixel_spacing_mm[1] / self.magnification(points_patient)

    def detector_corners_patient(self) -> FloatArray:
        """(4, 3) patient mm of the detector's corner pixel centres (0,0), (W-1,0), (W-1,H-1), (0,H-1)."""
        px = np.array([[0, 0], [self.columns - 1, 0], [self.columns - 1, self.rows - 1], [0, self.rows - 1]], float)
        S, dirs = self.rays(px)
        cos = dirs @ self.central_ray_patient
        out: FloatArray = S + dirs * (self.sid_mm / cos)[:, None]
        return out

    def in_image(self, pixels: ArrayLike, margin_px: float = 0.0) -> np.ndarray:
        """Boolean mask of pixels inside the image (by ``margin_px``)."""
        px = np.atleast_2d(np.asarray(pixels, dtype=np.float64))
        with np.errstate(invalid="ignore"):
            return np.asarray(
                (px[:, 0] >= -0.5 + margin_px)
                & (px[:, 0] <= self.columns - 0.5 - margin_px)
                & (px[:, 1] >= -0.5 + margin_px)
                & (px[:, 1] <= self.rows - 0.5 - margin_px),
                dtype=bool,
            )

    def __repr__(self) -> str:
        flips = ("C" if self.flip_columns else "") + ("R" if self.flip_rows else "")
        return (
            f"CArmProjection({self.source or '-'}: α={self.primary_deg:+.1f}° β={self.secondary_deg:+.1f}° "
            f"SID={self.sid_mm:.1f} SOD={self.sod_mm:.1f} mm, {self.columns}x{self.rows} px, "
            f"flip={flips or 'none'})"
        )


def _needs_flip(axis_lps: FloatArray, code: str, source: str, what: str) -> bool:
    vec = orientation_vector(code)
    dot = float(axis_lps @ vec)
    if abs(dot) < 0.3:
        raise CArmGeometryError(
            f"{source}: PatientOrientation for {what} is {code!r}, which is almost perpendicular to the "
            f"detector {what} direction {np.round(axis_lps, 3).tolist()} from the positioner angles: inconsistent tags"
        )
    return dot < 0


def load_views(items: Sequence[Any]) -> list[CArmProjection]:
    """Projections for two or more images (paths or Datasets); a single image is refused."""
    if isinstance(items, (str, os.PathLike)):
        items = [items]
    items = list(items)
    if len(items) < 2:
        raise CArmGeometryError(
            f"two-view registration needs at least two C-arm images from different directions, got {len(items)}"
        )
    views = [CArmProjection.from_dicom(x) for x in items]
    for i in range(len(views)):
        for j in range(i + 1, len(views)):
            c = float(views[i].central_ray_patient @ views[j].central_ray_patient)
            if c > math.cos(math.radians(10.0)):
                raise CArmGeometryError(
                    f"{views[i].source} and {views[j].source}: central rays only "
                    f"{math.degrees(math.acos(min(1.0, c))):.1f}° apart; two views need ≥ 10° between directions"
                )
    return views
