"""The needle as the tracker knows it: a kinematic prior (robot FK) and an image estimate.

All points are patient LPS mm; directions are unit vectors in patient LPS pointing from the entry
(skin) toward the tip (docs/conventions.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray


class LocalizationError(ValueError):
    """Input to the localisation that cannot be used (names the argument and what is wrong)."""


def as_point(v: ArrayLike, name: str) -> FloatArray:
    """A finite 3-vector (patient mm) or a :class:`LocalizationError` naming ``name``."""
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise LocalizationError(f"{name}: expected 3 components, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise LocalizationError(f"{name}: contains NaN or infinite values ({a.tolist()})")
    return a


def as_unit(v: ArrayLike, name: str) -> FloatArray:
    """A finite, non-zero 3-vector scaled to unit length."""
    a = as_point(v, name)
    n = float(np.linalg.norm(a))
    if n < 1e-9:
        raise LocalizationError(f"{name}: zero-length direction")
    return a / n


@dataclass(frozen=True)
class NeedlePrior:
    """Where the robot's forward kinematics says the needle is.

    The tip is ``entry_patient + depth_mm · direction_patient``.
    """

    entry_patient: FloatArray
    """Skin entry point predicted by the FK (patient LPS mm)."""
    direction_patient: FloatArray
    """Unit insertion direction (patient LPS), entry → tip."""
    depth_mm: float
    """Insertion depth past the entry point along ``direction_patient`` (mm, ≥ 0)."""
    lateral_sigma_mm: float = 5.0
    """Expected FK error across the needle (mm): sets the ROI margin and the prior-agreement confidence."""
    inserted_mm: float | None = None
    """Odometer: the sum of the insertions commanded so far (mm), if the caller keeps one. Unlike
    ``depth_mm`` it does not change when joint counts are re-referenced, so the difference between two priors
    is the insertion that really took place (less the few steps skipping may lose)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "entry_patient", as_point(self.entry_patient, "prior.entry_patient"))
        object.__setattr__(self, "direction_patient", as_unit(self.direction_patient, "prior.direction_patient"))
        d = float(self.depth_mm)
        if not np.isfinite(d) or d < 0:
            raise LocalizationError(f"prior.depth_mm must be finite and >= 0, got {self.depth_mm}")
        object.__setattr__(self, "depth_mm", d)
        s = float(self.lateral_sigma_mm)
        if not np.isfinite(s) or s <= 0:
            raise LocalizationError(f"prior.lateral_sigma_mm must be > 0, got {self.lateral_sigma_mm}")
        object.__setattr__(self, "lateral_sigma_mm", s)

    @property
    def tip_patient(self) -> FloatArray:
        """Predicted physical tip (patient LPS mm)."""
        out: FloatArray = self.entry_patient + self.depth_mm * self.direction_patient
        return out


@dataclass(frozen=True)
class NeedleEstimate:
    """The needle found in one refined slice (and the cross-sections, when fused).

    ``entry_patient`` / ``tip_patient`` are the *physical* points (artifact-to-tip offset corrected);
    ``artifact_*`` are the ends of the dark artifact as segmented, before the correction.
    """

    entry_patient: FloatArray
    """Physical entry point, patient LPS mm."""
    tip_patient: FloatArray
    """Physical tip, patient LPS mm."""
    axis_patient: FloatArray
    """Unit direction of the needle, entry → tip (patient LPS): the centre-line fit over the whole mask
    (with the cross-section line's out-of-plane slope when fused), not merely ``tip − entry``."""
    confidence: float
    """0..1, the weighted geometric mean of ``confidence_terms`` (docs/tracking.md)."""
    confidence_terms: Mapping[str, float] = field(default_factory=dict)
    """Each factor of the confidence in 0..1: size, linearity, score, prior, cross_sections."""
    artifact_entry_patient: FloatArray = field(default_factory=lambda: np.full(3, np.nan))
    """Entry end of the segmented artifact, uncorrected (patient mm)."""
    artifact_tip_patient: FloatArray = field(default_factory=lambda: np.full(3, np.nan))
    """Tip end of the segmented artifact, uncorrected (patient mm)."""
    angle_to_b0_deg: float = float("nan")
    """Angle between the needle line and B0, 0..90°."""
    readout: str = "unknown"
    """How the slice's readout runs relative to the needle: ``along_tip``, ``along_entry`` or ``across``."""
    tip_offset_mm: float = 0.0
    """Applied correction along the axis: physical tip = artifact tip + offset · axis (mm)."""
    entry_offset_mm: float = 0.0
    """Applied correction at the entry: physical entry = artifact entry + offset · axis (mm)."""
    lateral_offset_mm: float = 0.0
    """Applied in-plane shift across the needle, along the readout's perpendicular part (mm)."""
    n_pixels: int = 0
    """Mask pixels used."""
    explained_variance_ratio: float = float("nan")
    """In-plane PCA: λ1 / (λ1 + λ2) of the mask points."""
    width_mm: float = float("nan")
    """Median width of the artifact across the axis (mm)."""
    orientation_known: bool = True
    """False when no prior told tip from entry (then the tip is the end along +axis with its largest
    component positive, an arbitrary but deterministic choice)."""
    score: float | None = None
    """Segmentation score of the mask, if given."""
    through_plane_fused: bool = False
    """True when the out-of-plane coordinate came from the cross-section axis line."""
    entry_observed: bool = True
    """False when the needle ran so close to B0 that its shaft left no artifact: the entry is then the
    prior's entry projected on the located axis (the mask is the tip's bloom only)."""
    tip_source: str = "image"
    """``"image"``: the tip is the mask's end; ``"kinematics"``: the mask ran on beyond where the needle can
    be (a dark structure in line with the tip, e.g. the lesion it is entering), so the tip is the last
    image tip advanced by the robot's insertion since (see ``TrackerConfig.tip_overshoot_mm``)."""
    tip_offset_source: str = "table"
    """Where ``tip_offset_mm`` came from: ``"table"`` (the offset table, per angle to B0 and readout) or
    ``"refiner"`` (the learned tip refiner, read from the slice around the artifact's end; the tracker's
    ``tip_refiner``)."""

    @property
    def length_mm(self) -> float:
        """Physical entry-to-tip distance (mm)."""
        return float(np.linalg.norm(self.tip_patient - self.entry_patient))

    @property
    def midpoint_patient(self) -> FloatArray:
        out: FloatArray = 0.5 * (self.entry_patient + self.tip_patient)
        return out
