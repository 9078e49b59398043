"""The simulated scanner's rendering seam: what it draws (``SliceRenderer``) and where the needle is
(``WorldSource``).

The scanner never decides where the needle is: a ``WorldSource`` (the simulated robot controller's
truth, or a ``StaticWorld`` in tests) gives the REAL needle and fiducials in patient LPS mm, and a
``SliceRenderer`` turns (slice pose, world) into an image. ``MRSimRenderer`` uses the physics-based
``tracker_core.mrsim``; ``VolumeResliceRenderer`` reslices a static ``Volume`` (and darkens a simple
cylinder where the needle is), for runs without mrsim.
"""

from __future__ import annotations

import importlib
import threading
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray, SlicePose, transform_points
from tracker_core.volume import Volume

#: Outer diameters (mm) by gauge (shared/physics.md).
GAUGE_DIAMETER_MM = {9: 3.76, 10: 3.40, 11: 3.05, 12: 2.77, 14: 2.11, 16: 1.65, 18: 1.27, 20: 0.91}


@dataclass(frozen=True)
class NeedleState:
    """The real needle, patient LPS mm: the physical tip and the unit direction from hub to tip."""

    tip_patient: FloatArray
    direction_patient: FloatArray
    gauge: int = 14
    length_mm: float = 150.0
    entry_patient: FloatArray | None = None
    """Where the needle enters the tissue, if the world knows it."""

    def __post_init__(self) -> None:
        tip = np.asarray(self.tip_patient, dtype=np.float64).reshape(3)
        d = np.asarray(self.direction_patient, dtype=np.float64).reshape(3)
        n = float(np.linalg.norm(d))
        if not np.all(np.isfinite(tip)) or not np.isfinite(n) or n < 1e-9:
            raise ValueError(f"NeedleState: tip {tip} / direction {d} must be finite with a non-zero direction")
        object.__setattr__(self, "tip_patient", tip)
        object.__setattr__(self, "direction_patient", d / n)
        if self.entry_patient is not None:
            object.__setattr__(self, "entry_patient", np.asarray(self.entry_patient, dtype=np.float64).reshape(3))

    @property
    def hub_patient(self) -> FloatArray:
        out: FloatArray = self.tip_patient - self.length_mm * self.direction_patient
        return out

    def to_json(self) -> dict[str, Any]:
        return {"tip_patient_mm": self.tip_patient.tolist(), "direction_patient": self.direction_patient.tolist(),
                "entry_patient_mm": None if self.entry_patient is None else self.entry_patient.tolist(),
                "gauge": self.gauge, "length_mm": self.length_mm}


@runtime_checkable
class WorldSource(Protocol):
    """Where things really are, now (thread-safe; called from the scanner's acquisition loop)."""

    def needle(self) -> NeedleState | None: ...

    def fiducials_patient(self) -> FloatArray | None:
        """N×3 robot fiducial centres in patient LPS mm, or None."""
        ...


def fiducial_radius_of(world: object) -> float | None:
    """The world's fiducial sphere radius (mm) if it states one (``fiducial_radius_mm()``), else None."""
    fn = getattr(world, "fiducial_radius_mm", None)
    return None if fn is None else float(fn())


@runtime_checkable
class SliceRenderer(Protocol):
    """Draws what the scanner acquires."""

    def render_slice(self, pose: SlicePose, shape: tuple[int, int], spacing_mm: tuple[float, float],
                     thickness_mm: float) -> tuple[np.ndarray, dict[str, Any]]:
        """A float image (rows × columns; columns along ``pose.phase``, rows along ``pose.read``) and a
        JSON-able truth dict, for the world as it is at the call."""
        ...

    def render_volume(self) -> Volume:
        """The 3D (pre-op) volume as acquired now."""
        ...


class StaticWorld:
    """A ``WorldSource`` whose needle and fiducials are set by hand (tests, the scanner on its own)."""

    def __init__(self, needle: NeedleState | None = None, fiducials_patient: ArrayLike | None = None) -> None:
        self._lock = threading.Lock()
        self._needle = needle
        self._fid = None if fiducials_patient is None else np.asarray(fiducials_patient, dtype=np.float64)

    def needle(self) -> NeedleState | None:
        with self._lock:
            return self._needle

    def fiducials_patient(self) -> FloatArray | None:
        with self._lock:
            return None if self._fid is None else self._fid.copy()

    def set_needle(self, needle: NeedleState | None) -> None:
        with self._lock:
            self._needle = needle

    def set_fiducials(self, fiducials_patient: ArrayLike | None) -> None:
        with self._lock:
            self._fid = None if fiducials_patient is None else np.asarray(fiducials_patient, dtype=np.float64)


def ellipsoid_phantom(shape_kji: tuple[int, int, int] = (48, 96, 96), spacing_mm: float = 2.0,
                      seed: int = 0) -> Volume:
    """A simple breast-like test volume (LPS-aligned, centred on the origin): an ellipsoid of tissue
    (value ~1) with a fatty rim (~0.6), a bright spherical lesion and mild smooth texture."""
    k, j, i = shape_kji
    rng = np.random.default_rng(seed)
    origin = -0.5 * spacing_mm * (np.array([i, j, k], dtype=np.float64) - 1)
    zz, yy, xx = np.meshgrid(*(origin[a] + spacing_mm * np.arange(n) for a, n in ((2, k), (1, j), (0, i))),
                             indexing="ij")
    r = np.sqrt((xx / (0.45 * i * spacing_mm)) ** 2 + (yy / (0.45 * j * spacing_mm)) ** 2
                + (zz / (0.45 * k * spacing_mm)) ** 2)
    img = np.where(r < 1.0, 1.0, 0.02) - 0.4 * ((r > 0.85) & (r < 1.0))
    lesion = (xx - 8.0) ** 2 + (yy + 5.0) ** 2 + (zz - 3.0) ** 2 < 8.0 ** 2
    img = img + 0.5 * lesion
    from scipy.ndimage import gaussian_filter

    img = img + 0.05 * gaussian_filter(rng.standard_normal(img.shape), 3.0) * (r < 1.0)
    return Volume.from_axes(img.astype(np.float32), origin, [spacing_mm] * 3)


class VolumeResliceRenderer:
    """Reslices a static ``Volume`` (``Volume.reslice``: trilinear, averaged over the slice thickness) and darkens a
    cylinder of the needle's diameter where the world's needle crosses the slab. No MR physics."""

    def __init__(self, volume: Volume | None = None, world: WorldSource | None = None, noise_sd: float = 0.0,
                 seed: int = 0) -> None:
        self.volume = volume if volume is not None else ellipsoid_phantom()
        self.world = world
        self.noise_sd = float(noise_sd)
        self._rng = np.random.default_rng(seed)

    def render_slice(self, pose: SlicePose, shape: tuple[int, int], spacing_mm: tuple[float, float],
                     thickness_mm: float) -> tuple[np.ndarray, dict[str, Any]]:
        rows, cols = int(shape[0]), int(shape[1])
        img, T = self.volume.reslice(pose, (rows, cols), spacing_mm, order=1, thickness_mm=float(thickness_mm),
                                     n_samples=3 if thickness_mm > 0 else None)
        uu, vv = np.meshgrid(np.arange(cols, dtype=np.float64), np.arange(rows, dtype=np.float64), indexing="xy")
        truth: dict[str, Any] = {"renderer": "volume-reslice", "needle": None, "needle_in_slice": False}
        needle = self.world.needle() if self.world is not None else None
        if needle is not None:
            truth["needle"] = needle.to_json()
            pts = transform_points(T, np.stack([uu.ravel(), vv.ravel(), np.zeros(uu.size)], axis=1))
            d = _distance_to_segment(pts, needle.hub_patient, needle.tip_patient)
            radius = 0.5 * GAUGE_DIAMETER_MM.get(needle.gauge, 2.0) + 1.0
            void = (d < radius).reshape(rows, cols)
            truth["needle_in_slice"] = bool(void.any())
            img = np.where(void, 0.05 * img, img)
        if self.noise_sd > 0:
            img = np.abs(img + self.noise_sd * self._rng.standard_normal(img.shape))
        return img.astype(np.float32), truth

    def render_volume(self) -> Volume:
        return Volume(self.volume.array.astype(np.float32), self.volume.T_patient_voxel.copy())


def _distance_to_segment(p: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    out: FloatArray = np.linalg.norm(p - (a + t[:, None] * ab), axis=1)
    return out


def jsonable(obj: Any, max_items: int = 64) -> Any:
    """A truth dict made JSON-safe: arrays become lists (big arrays summarised by their shape)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v, max_items) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v, max_items) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist() if obj.size <= max_items else {"array_shape": list(obj.shape), "dtype": str(obj.dtype)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    if hasattr(obj, "__dict__"):
        return jsonable(vars(obj), max_items)
    return repr(obj)


class MRSimRenderer:
    """Renders with the physics-based ``tracker_core.mrsim`` simulator, drawing the world's real needle
    and fiducials. ``simulator`` defaults to ``MRSimulator(Phantom.breast(seed), field_strength_T, seed)``;
    ``volume_spacing_mm`` is the 3D volume's isotropic spacing (1.5 mm: 192×192×128, the paper's)."""

    def __init__(self, world: WorldSource | None = None, *, simulator: Any = None, field_strength_T: float = 1.5,
                 seed: int = 0, volume_spacing_mm: float = 1.5) -> None:
        mrsim: Any = importlib.import_module("tracker_core.mrsim")
        if not hasattr(mrsim, "MRSimulator"):
            raise ImportError("tracker_core.mrsim has no MRSimulator yet")
        self._mrsim = mrsim
        self.world = world
        self.simulator = simulator if simulator is not None else mrsim.MRSimulator(
            mrsim.Phantom.breast(seed=seed), field_strength_T=field_strength_T, seed=seed)
        self.volume_spacing_mm = float(volume_spacing_mm)
        self._lock = threading.Lock()
        self._count = 0

    def _needle(self) -> Any:
        n = self.world.needle() if self.world is not None else None
        if n is None:
            return None
        return self._mrsim.Needle(tip_patient=n.tip_patient, direction_patient=n.direction_patient,
                                  length_mm=n.length_mm, gauge=n.gauge)

    def render_slice(self, pose: SlicePose, shape: tuple[int, int], spacing_mm: tuple[float, float],
                     thickness_mm: float) -> tuple[np.ndarray, dict[str, Any]]:
        with self._lock:
            self._count += 1
            noise_seed = self._count
        fid = self.world.fiducials_patient() if self.world is not None else None
        res = self.simulator.slice(pose, self._needle(), shape=(int(shape[0]), int(shape[1])),
                                   spacing=(float(spacing_mm[0]), float(spacing_mm[1])),
                                   thickness_mm=float(thickness_mm), fiducials_patient=fid,
                                   fiducial_radius_mm=fiducial_radius_of(self.world), noise_seed=noise_seed)
        truth = {"renderer": "mrsim", "needle": jsonable(res.truth),
                 "artifact_pixels": int(np.count_nonzero(res.artifact_mask))}
        return np.asarray(res.image, dtype=np.float32), truth

    def render_volume(self) -> Volume:
        fid = self.world.fiducials_patient() if self.world is not None else None
        vol = self.simulator.volume(needle=self._needle(), fiducials_patient=fid,
                                    fiducial_radius_mm=fiducial_radius_of(self.world),
                                    spacing_mm=self.volume_spacing_mm)
        return Volume(np.asarray(vol.array, dtype=np.float32), np.asarray(vol.T_patient_voxel, dtype=np.float64))


def default_renderer(world: WorldSource | None = None, *, prefer_mrsim: bool = True, seed: int = 0
                     ) -> SliceRenderer:
    """``MRSimRenderer`` when ``tracker_core.mrsim`` imports, else ``VolumeResliceRenderer``."""
    if prefer_mrsim:
        try:
            return MRSimRenderer(world, seed=seed)
        except ImportError:
            pass
    return VolumeResliceRenderer(world=world, seed=seed)
