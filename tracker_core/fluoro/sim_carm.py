"""A simulated C-arm: ray-cast attenuation images of analytic phantoms, written as XA DICOM.

Each pixel's line integral ∫μ dl along the ray from the focal spot to the pixel centre is the sum of
analytic chord lengths through spheres (metal fiducials, targets), ellipsoids and boxes (soft tissue,
bone, wax, acrylic) times their attenuation (1/mm). Spheres are supersampled (3×3 per pixel) so their
edges are not aliased. The detected quanta are ``N0·exp(−∫μ)``, blurred by the scintillator and given
Poisson noise (Gaussian approximation), and stored as 16-bit MONOCHROME2 (attenuating = dark).

The geometry written into the DICOM tags is the *nominal* one; the image is rendered with a *true*
geometry that differs by random perturbations (primary/secondary angle, SID, SOD, isocentre sag,
detector in-plane rotation and lateral shift), as a mobile C-arm flexes. The true projection is kept as
ground truth on :class:`SimulatedImage`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy import ndimage

from tracker_core.geometry import FloatArray

from .carm import CArmProjection, carm_axes

XA_SOP_CLASS_UID = "1.2.840.10008.5.1.4.1.1.12.1"


@dataclass(frozen=True)
class Sphere:
    """A homogeneous sphere: centre in patient mm, radius mm, linear attenuation 1/mm."""

    center: FloatArray
    radius_mm: float
    mu_per_mm: float
    label: str = ""


@dataclass(frozen=True)
class Ellipsoid:
    """A homogeneous ellipsoid; ``R`` columns are its axes in patient LPS, ``semi_axes_mm`` their half lengths."""

    center: FloatArray
    semi_axes_mm: FloatArray
    mu_per_mm: float
    R: FloatArray = field(default_factory=lambda: np.eye(3))


@dataclass(frozen=True)
class Box:
    """A homogeneous box; ``R`` columns are its edges' directions in patient LPS."""

    center: FloatArray
    half_extents_mm: FloatArray
    mu_per_mm: float
    R: FloatArray = field(default_factory=lambda: np.eye(3))


@dataclass
class Phantom:
    """Everything in the beam, in patient mm."""

    spheres: list[Sphere] = field(default_factory=list)
    ellipsoids: list[Ellipsoid] = field(default_factory=list)
    boxes: list[Box] = field(default_factory=list)


def _ellipsoid_chords(o: FloatArray, d: FloatArray, e: Ellipsoid) -> FloatArray:
    """Chord lengths (mm) of rays ``o + t·d`` through an ellipsoid; ``d`` is (3, N), unit columns."""
    A = np.asarray(e.R).T / np.asarray(e.semi_axes_mm)[:, None]  # patient → unit-sphere coordinates
    o2 = A @ (o - e.center)
    d2 = A @ d  # (3, N): a 3×3 by 3×N product, component-wise below (no per-ray matmul)
    a = d2[0] * d2[0] + d2[1] * d2[1] + d2[2] * d2[2]
    b = 2.0 * (o2[0] * d2[0] + o2[1] * d2[1] + o2[2] * d2[2])
    c = float(o2 @ o2) - 1.0
    disc = b * b - 4.0 * a * c
    np.maximum(disc, 0.0, out=disc)
    return np.asarray(np.sqrt(disc) / a, dtype=np.float64)


def _box_chords(o: FloatArray, d: FloatArray, b: Box) -> FloatArray:
    """Chord lengths (mm) of rays ``o + t·d`` through a box (slab method); ``d`` is (3, N), unit columns."""
    Rt = np.asarray(b.R).T
    o2 = Rt @ (o - b.center)
    d2 = Rt @ d
    h = np.asarray(b.half_extents_mm, dtype=np.float64)
    n = d.shape[1]
    tmin = np.full(n, -np.inf)
    tmax = np.full(n, np.inf)
    for k in range(3):
        dk = d2[k]
        small = np.abs(dk) < 1e-12
        inv = 1.0 / np.where(small, 1e-12, dk)
        t1 = (-h[k] - o2[k]) * inv
        t2 = (h[k] - o2[k]) * inv
        lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
        if small.any():  # parallel to this slab: inside it for all t, or never
            inside = abs(o2[k]) <= h[k]
            lo[small] = -np.inf if inside else np.inf
            hi[small] = np.inf if inside else -np.inf
        np.maximum(tmin, lo, out=tmin)
        np.minimum(tmax, hi, out=tmax)
    return np.clip(tmax - tmin, 0.0, None)


def _pixel_bbox(
    view: CArmProjection, center: FloatArray, half: FloatArray, R: FloatArray
) -> tuple[int, int, int, int] | None:
    """Pixel rectangle (v0, v1, u0, u1), inclusive, covering the projection of an oriented box; None if off-image."""
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float) * half
    pts = corners @ np.asarray(R).T + center
    if np.any(view.depth_mm(pts) <= 1.0):
        return (0, view.rows - 1, 0, view.columns - 1)
    uv = view.project(pts)
    u0, u1 = int(np.floor(uv[:, 0].min())) - 1, int(np.ceil(uv[:, 0].max())) + 1
    v0, v1 = int(np.floor(uv[:, 1].min())) - 1, int(np.ceil(uv[:, 1].max())) + 1
    u0, v0 = max(u0, 0), max(v0, 0)
    u1, v1 = min(u1, view.columns - 1), min(v1, view.rows - 1)
    if u0 > u1 or v0 > v1:
        return None
    return (v0, v1, u0, u1)


def _pixel_directions(view: CArmProjection) -> tuple[FloatArray, FloatArray]:
    """Source (3,) and unit ray directions ``(3, rows, columns)`` to every pixel centre, patient frame.

    Built separably (column term + row term + central ray) so no per-pixel matrix product is needed.
    """
    K, R = view.K, view.T_camera_patient[:3, :3]
    a = (np.arange(view.columns) - K[0, 2]) / K[0, 0]
    b = (np.arange(view.rows) - K[1, 2]) / K[1, 1]
    dirs = np.empty((3, view.rows, view.columns))
    for k in range(3):  # patient component k of R^T (a, b, 1) = a·R[0,k] + b·R[1,k] + R[2,k]
        dirs[k] = b[:, None] * R[1, k] + (a[None, :] * R[0, k] + R[2, k])
    dirs /= np.sqrt(dirs[0] ** 2 + dirs[1] ** 2 + dirs[2] ** 2)
    return view.source_patient, dirs


def render_line_integrals(view: CArmProjection, phantom: Phantom, supersample: int = 3) -> FloatArray:
    """∫μ dl for every pixel of ``view`` (``[row, column]``), dimensionless.

    Each primitive is evaluated only over the pixel rectangle its bounding box projects to.
    """
    H, W = view.rows, view.columns
    S, dirs = _pixel_directions(view)
    img = np.zeros((H, W))
    prims: list[tuple[Ellipsoid | Box, FloatArray]] = [
        (e, np.asarray(e.semi_axes_mm, float)) for e in phantom.ellipsoids
    ]
    prims += [(b, np.asarray(b.half_extents_mm, float)) for b in phantom.boxes]
    for prim, half in prims:
        bb = _pixel_bbox(view, np.asarray(prim.center, float), half, np.asarray(prim.R, float))
        if bb is None:
            continue
        v0, v1, u0, u1 = bb
        d = dirs[:, v0 : v1 + 1, u0 : u1 + 1].reshape(3, -1)
        chords = _ellipsoid_chords(S, d, prim) if isinstance(prim, Ellipsoid) else _box_chords(S, d, prim)
        img[v0 : v1 + 1, u0 : u1 + 1] += prim.mu_per_mm * chords.reshape(v1 - v0 + 1, u1 - u0 + 1)
    for s in phantom.spheres:
        _add_sphere(img, view, s, supersample)
    return img


def _add_sphere(img: FloatArray, view: CArmProjection, s: Sphere, n: int) -> None:
    c = np.asarray(s.center, dtype=np.float64)
    uv = view.project(c[None])[0]
    if not np.all(np.isfinite(uv)):
        return
    r_px = s.radius_mm * float(view.magnification(c[None])[0]) / min(view.pixel_spacing_mm) * 1.2 + 2
    u0, u1 = max(0, int(uv[0] - r_px)), min(view.columns - 1, int(uv[0] + r_px) + 1)
    v0, v1 = max(0, int(uv[1] - r_px)), min(view.rows - 1, int(uv[1] + r_px) + 1)
    if u0 > u1 or v0 > v1:
        return
    offs = (np.arange(n) + 0.5) / n - 0.5
    vv, uu = np.mgrid[v0 : v1 + 1, u0 : u1 + 1]
    acc = np.zeros(uu.shape)
    for dv in offs:
        for du in offs:
            px = np.column_stack([(uu + du).ravel(), (vv + dv).ravel()])
            S, dirs = view.rays(px)
            w = c - S
            along = dirs @ w
            dist2 = float(w @ w) - along * along
            acc += (2.0 * np.sqrt(np.clip(s.radius_mm**2 - dist2, 0.0, None))).reshape(uu.shape)
    img[v0 : v1 + 1, u0 : u1 + 1] += s.mu_per_mm * acc / (n * n)


@dataclass(frozen=True)
class GeometryPerturbation:
    """Standard deviations of how the true geometry departs from the DICOM tags (C-arm flex)."""

    primary_deg: float = 0.5
    secondary_deg: float = 0.5
    sid_mm: float = 1.0
    sod_mm: float = 3.0
    isocenter_mm: float = 1.0
    """Isocentre sag / drift, each axis."""
    detector_rotation_deg: float = 0.2
    """In-plane rotation of the detector about the central ray."""
    principal_point_px: float = 2.0
    """Lateral detector shift (principal point away from the image centre), each axis."""

    @classmethod
    def none(cls) -> GeometryPerturbation:
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SimulatedImage:
    """One simulated exposure: stored pixels, the DICOM (nominal) geometry and the true one."""

    pixels: np.ndarray
    """uint16 ``[row, column]``, MONOCHROME2."""
    view_dicom: CArmProjection
    """What the tags say (what a reader of the file gets)."""
    view_true: CArmProjection
    """The geometry the image was actually rendered with (ground truth)."""
    patient_orientation: tuple[str, str]

    def intensity(self) -> FloatArray:
        return np.asarray(self.pixels, dtype=np.float64)

    def write_dicom(self, path: str | os.PathLike[str], *, instance: int = 1, series_uid: str | None = None) -> str:
        """Write a single-frame XA Image Storage file with the nominal geometry tags."""
        ds = xa_dataset(self, instance=instance, series_uid=series_uid)
        p = os.fspath(path)
        ds.save_as(p, enforce_file_format=True)
        return p


def patient_orientation_code(vec: ArrayLike) -> str:
    """DICOM orientation letters for an LPS direction, most significant first (components ≥ 0.25)."""
    v = np.asarray(vec, dtype=np.float64)
    letters = (("L", "R"), ("P", "A"), ("H", "F"))
    order = np.argsort(-np.abs(v))
    out = [letters[i][0] if v[i] > 0 else letters[i][1] for i in order if abs(v[i]) >= 0.25]
    return "".join(out) or letters[int(order[0])][0 if v[order[0]] > 0 else 1]


@dataclass
class SimulatedCArm:
    """An isocentric mobile C-arm with a flat detector (defaults close to a Ziehm Vision RFD class unit)."""

    sid_mm: float = 1000.0
    sod_mm: float = 620.0
    rows: int = 1024
    columns: int = 1024
    pixel_spacing_mm: tuple[float, float] = (0.3, 0.3)
    """ImagerPixelSpacing (row, column) at the detector, mm."""
    n0_quanta: float = 20000.0
    """Detected quanta per pixel with nothing in the beam."""
    blur_px: float = 0.6
    """Scintillator blur, Gaussian sigma in pixels."""
    perturbation: GeometryPerturbation = field(default_factory=GeometryPerturbation)
    mirror_columns: bool = True
    """Store images mirrored left-right (viewed from the detector side, as displayed); PatientOrientation says so."""

    def nominal_view(self, primary_deg: float, secondary_deg: float, *, scale: int = 1) -> CArmProjection:
        """The view the tags describe (optionally binned by ``scale`` for small test images)."""
        return CArmProjection.from_angles(
            sid_mm=self.sid_mm,
            sod_mm=self.sod_mm,
            primary_deg=primary_deg,
            secondary_deg=secondary_deg,
            pixel_spacing_mm=(self.pixel_spacing_mm[0] * scale, self.pixel_spacing_mm[1] * scale),
            rows=self.rows // scale,
            columns=self.columns // scale,
            flip_columns=self.mirror_columns,
            source=f"sim α={primary_deg:+.0f} β={secondary_deg:+.0f}",
        )

    def true_view(self, primary_deg: float, secondary_deg: float, rng: np.random.Generator) -> CArmProjection:
        """A perturbed geometry near the nominal one."""
        p = self.perturbation
        a = primary_deg + rng.normal(0, p.primary_deg)
        b = float(np.clip(secondary_deg + rng.normal(0, p.secondary_deg), -90, 90))
        sid = self.sid_mm + rng.normal(0, p.sid_mm)
        sod = self.sod_mm + rng.normal(0, p.sod_mm)
        iso = rng.normal(0, p.isocenter_mm, 3)
        pp = (
            (self.columns - 1) / 2 + rng.normal(0, p.principal_point_px),
            (self.rows - 1) / 2 + rng.normal(0, p.principal_point_px),
        )
        view = CArmProjection.from_angles(
            sid_mm=sid,
            sod_mm=sod,
            primary_deg=a,
            secondary_deg=b,
            pixel_spacing_mm=self.pixel_spacing_mm,
            rows=self.rows,
            columns=self.columns,
            flip_columns=self.mirror_columns,
            isocenter_patient=iso,
            principal_point_px=pp,
            source=f"true α={a:+.2f} β={b:+.2f}",
        )
        g = math.radians(rng.normal(0, p.detector_rotation_deg))
        Rz = np.eye(4)
        Rz[:2, :2] = [[math.cos(g), -math.sin(g)], [math.sin(g), math.cos(g)]]
        return view.with_pose(Rz @ view.T_camera_patient)

    def expose(self, phantom: Phantom, view_true: CArmProjection, rng: np.random.Generator) -> np.ndarray:
        """Render, blur, add quantum noise; uint16 MONOCHROME2 pixels."""
        line = render_line_integrals(view_true, phantom)
        quanta = self.n0_quanta * np.exp(-line)
        if self.blur_px > 0:
            quanta = ndimage.gaussian_filter(quanta, self.blur_px)
        noisy = quanta + np.sqrt(np.clip(quanta, 1e-3, None)) * rng.standard_normal(quanta.shape)
        scale = 60000.0 / self.n0_quanta
        return np.asarray(np.clip(np.round(noisy * scale), 1, 65535), dtype=np.uint16)

    def acquire(
        self, phantom: Phantom, primary_deg: float, secondary_deg: float, rng: np.random.Generator
    ) -> SimulatedImage:
        """One exposure from nominal angles: perturbed true geometry, rendered image, nominal tags."""
        nominal = self.nominal_view(primary_deg, secondary_deg)
        truth = self.true_view(primary_deg, secondary_deg, rng)
        pixels = self.expose(phantom, truth, rng)
        u, v, _ = carm_axes(primary_deg, secondary_deg)
        col_dir = -u if self.mirror_columns else u
        po = (patient_orientation_code(col_dir), patient_orientation_code(v))
        return SimulatedImage(pixels=pixels, view_dicom=nominal, view_true=truth, patient_orientation=po)


def xa_dataset(img: SimulatedImage, *, instance: int = 1, series_uid: str | None = None) -> Any:
    """A pydicom Dataset (XA Image Storage) carrying the nominal geometry of ``img``."""
    import pydicom
    from pydicom.dataset import FileMetaDataset
    from pydicom.uid import UID, ExplicitVRLittleEndian, generate_uid

    v = img.view_dicom
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = UID(XA_SOP_CLASS_UID)
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = pydicom.Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = XA_SOP_CLASS_UID
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.StudyInstanceUID = generate_uid()
    ds.SeriesInstanceUID = series_uid if series_uid else generate_uid()
    ds.Modality = "XA"
    ds.Manufacturer = "needle-console simulated C-arm"
    ds.PatientName = "Phantom^Fluoro"
    ds.PatientID = "SIM"
    ds.PatientPosition = "HFS"
    ds.InstanceNumber = instance
    ds.ImageType = ["ORIGINAL", "PRIMARY", "SINGLE PLANE"]
    ds.PositionerType = "CARM"
    ds.PositionerPrimaryAngle = round(v.primary_deg, 4)
    ds.PositionerSecondaryAngle = round(v.secondary_deg, 4)
    ds.DistanceSourceToDetector = round(v.sid_mm, 3)
    ds.DistanceSourceToPatient = round(v.sod_mm, 3)
    ds.EstimatedRadiographicMagnificationFactor = round(v.sid_mm / v.sod_mm, 6)
    ds.ImagerPixelSpacing = [round(v.pixel_spacing_mm[0], 6), round(v.pixel_spacing_mm[1], 6)]
    ds.PatientOrientation = list(img.patient_orientation)
    ds.KVP = 70
    ds.Rows, ds.Columns = int(img.pixels.shape[0]), int(img.pixels.shape[1])
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = 16
    ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 0
    ds.PixelData = np.ascontiguousarray(img.pixels, dtype=np.uint16).tobytes()
    return ds


def write_pair(images: Sequence[SimulatedImage], folder: str | os.PathLike[str], stem: str = "view") -> list[str]:
    """Write the images of one acquisition as ``folder/stem_1.dcm`` … sharing a series UID."""
    from pydicom.uid import generate_uid

    os.makedirs(folder, exist_ok=True)
    series = generate_uid()
    return [
        im.write_dicom(os.path.join(folder, f"{stem}_{i + 1}.dcm"), instance=i + 1, series_uid=series)
        for i, im in enumerate(images)
    ]
