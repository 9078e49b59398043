"""The needle axis from the two cross-sections: the centres of their masks in patient mm.

The paper's step (g): the centre of the needle's mask in the entry slice and in the tip slice, each mapped
to patient LPS mm with that frame's own ``T_patient_pixel``; the axis is the unit vector from the first to
the second. A cross-section's centre is where the needle crosses the slab's mid-plane (the cut of a
straight needle by a slab is symmetric about that point), whatever the cut's obliquity.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray, check_affine
from tracker_core.localization import LocalizationError, check_mask, mask_points_patient

CrossSectionPurpose = Literal["entry", "tip"]


@dataclass(frozen=True)
class CrossSectionObservation:
    """The needle seen in one cross-section."""

    purpose: CrossSectionPurpose
    centre_patient: FloatArray
    """Centre of the mask, patient LPS mm (on the slice's mid-plane)."""
    normal_patient: FloatArray
    """Unit normal of the slice the centre was seen in."""
    n_pixels: int
    score: float | None
    acquired_at: float
    """Acquisition time stamp of the frame (seconds, the caller's clock)."""
    centre_sigma_mm: float | None = None
    """1-σ error of ``centre_patient`` in the slice's plane (mm), if the caller knows it (the tracker: the centre
    refiner's crossing, or the mask's centroid where the refiner could not read the slice)."""
    area_mm2: float | None = None
    """The mask's area in the slice's plane (mm²: ``n_pixels`` times the pixel's area), if the caller knows the
    pixel spacing (the tracker does)."""


@dataclass(frozen=True)
class AxisEstimate:
    """The axis through the two cross-section centres (patient LPS mm)."""

    entry_centre_patient: FloatArray
    tip_centre_patient: FloatArray
    direction_patient: FloatArray
    """Unit, entry centre → tip centre."""
    acquired_at: float
    """The later of the two frames' time stamps."""
    centre_sigma_mm: float | None = None
    """RMS of the two centres' 1-σ errors (mm) when both are known, so that the direction's σ is
    √2·``centre_sigma_mm`` / ``baseline_mm``; None otherwise."""

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.tip_centre_patient - self.entry_centre_patient))


def cross_section_centre(mask: ArrayLike, T_patient_pixel: ArrayLike) -> FloatArray:
    """Centroid of the mask's pixel centres in patient LPS mm."""
    m = check_mask(mask)
    T = check_affine(T_patient_pixel, "T_patient_pixel")
    if not m.any():
        raise LocalizationError("cross-section mask is empty")
    out: FloatArray = mask_points_patient(m, T).mean(axis=0)
    return out


def axis_from_cross_sections(entry: CrossSectionObservation, tip: CrossSectionObservation,
                             min_baseline_mm: float = 2.0) -> AxisEstimate:
    """The axis from the entry centre to the tip centre; refuses a baseline shorter than ``min_baseline_mm``."""
    d = tip.centre_patient - entry.centre_patient
    L = float(np.linalg.norm(d))
    if L < min_baseline_mm:
        raise LocalizationError(f"cross-section centres only {L:.2f} mm apart (< {min_baseline_mm} mm): "
                                "no axis")
    sig = None
    if entry.centre_sigma_mm is not None and tip.centre_sigma_mm is not None:
        sig = float(np.sqrt(0.5 * (entry.centre_sigma_mm**2 + tip.centre_sigma_mm**2)))
    return AxisEstimate(entry.centre_patient.copy(), tip.centre_patient.copy(), d / L,
                        max(entry.acquired_at, tip.acquired_at), sig)
