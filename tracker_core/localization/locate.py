"""``locate_needle``: the physical entry, tip and axis of the needle from a refined slice's mask.

Steps (docs/tracking.md): mask pixels → patient mm; PCA + centre-line fit → axis; run-length walk → the
artifact's ends; orientation from the kinematic prior (the tip is the end deeper along the insertion
direction); the artifact-to-physical offset from the calibrated table (angle to B0, readout relation);
optionally the out-of-plane coordinate from the cross-section axis line; a confidence per estimate.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray, check_affine, rotation_about_axis

from .mask_line import MaskLine, fit_mask_line
from .needle_types import LocalizationError, NeedleEstimate, NeedlePrior, as_point, as_unit
from .tip_offset import TipOffsetTable, angle_to_b0_deg, default_tip_offset_table, readout_relation

#: B0 in patient LPS for head-first supine: device +z = patient −z (tracker_core.geometry.T_device_patient).
B0_PATIENT_HFS: FloatArray = np.array([0.0, 0.0, -1.0])

#: Relative weights of the confidence terms in the weighted geometric mean.
CONFIDENCE_WEIGHTS: Mapping[str, float] = {
    "size": 1.0, "linearity": 1.0, "score": 1.0, "prior": 0.5, "cross_sections": 1.0,
}

#: Scales of the confidence terms (docs/tracking.md, "Confidence").
SIZE_PIXELS = 15.0
"""Mask size term: 1 − exp(−n / SIZE_PIXELS)."""
ASPECT_FULL = 3.0
"""Linearity term: (aspect − 1) / (ASPECT_FULL − 1), clipped; aspect = √(λ1/λ2)."""
PRIOR_ANGLE_SIGMA_DEG = 15.0
CROSS_SECTION_SIGMA_MM = 2.0
FIT_DIRECTION_FLOOR_DEG = 1.5
"""Systematic part of the in-plane direction error of the centre-line fit, added in quadrature to the fit's
own standard error when the fit is blended with another direction: the artifact's outline is lopsided in ways
the fit's residuals do not show (a short, wide bloom; a side lobe). Measured: 1.2–1.9° rms in-plane error
over two sets of 11 tip-accuracy insertions (docs/tracking.md, "Localisation", step 5)."""

FIT_WIDTH_TILT = 0.25
"""Default ``fit_width_tilt``: the part of the centre-line fit's in-plane direction error that grows with the
artifact's shape, 1-σ ``atan(fit_width_tilt · width / length)``, in quadrature with the fit's standard error,
in both blends. A short, wide artifact is a blob whose outline, lopsided by a slab that does not quite hold the
needle, tilts its centre line by far more than the fit's residuals show: 5–34° measured at 17–25 mm long and
9–11 mm wide, 3–6 times the fit's own standard error (docs/tracking.md, "Localisation", step 5). 0: the standard
error alone, as before the twelfth session."""


def _onto_line_out_of_plane(xs_line: tuple[FloatArray, FloatArray], a: FloatArray, n: FloatArray,
                            points: tuple[FloatArray, ...]) -> list[FloatArray] | None:
    """Each in-plane point (on the needle of in-plane direction ``a``) given the cross-section line's
    out-of-plane coordinate (along the slice normal ``n``) at the same along-needle position; None when the
    line does not run along the needle (it cannot say where the needle is)."""
    p0, d = xs_line
    da = float(d @ a)
    if abs(da) <= 0.5:
        return None
    return [X + float((p0 + (float((X - p0) @ a) / da) * d - X) @ n) * n for X in points]


def _line_in_slab(xs_line: tuple[FloatArray, FloatArray], line: MaskLine, max_mm: float | None) -> bool:
    """Whether the cross-section line runs along the fitted needle and, at both artifact ends, within
    ``max_mm`` of the slice plane (the slice sees the needle inside its slab; a line outside it is wrong)."""
    ends = (line.start_patient, line.end_patient)
    moved = _onto_line_out_of_plane(xs_line, line.axis_patient, line.normal_patient, ends)
    if moved is None:
        return False
    return max_mm is None or all(float(np.linalg.norm(m - X)) <= float(max_mm) for m, X in zip(moved, ends,
                                                                                               strict=True))


def _term_gauss(x: float, sigma: float) -> float:
    return float(np.exp(-0.5 * (x / sigma) ** 2))


def _distance_to_line(P: FloatArray, c: FloatArray, a: FloatArray) -> FloatArray:
    X = np.atleast_2d(P) - c
    out: FloatArray = np.linalg.norm(X - (X @ a)[:, None] * a[None, :], axis=1)
    return out


def combine_confidence(terms: Mapping[str, float], weights: Mapping[str, float] = CONFIDENCE_WEIGHTS) -> float:
    """Weighted geometric mean of the terms present (each clipped to [1e-6, 1])."""
    num = 0.0
    den = 0.0
    for k, v in terms.items():
        w = float(weights.get(k, 1.0))
        num += w * float(np.log(np.clip(v, 1e-6, 1.0)))
        den += w
    return float(np.exp(num / den)) if den > 0 else 0.0


def _shape_sigma_rad(line: MaskLine, width_tilt: float) -> float:
    """The shape term of the centre-line fit's direction error (:data:`FIT_WIDTH_TILT`), radians."""
    if width_tilt <= 0 or not (np.isfinite(line.width_mm) and line.length_mm > 0):
        return 0.0
    return float(np.arctan(width_tilt * line.width_mm / line.length_mm))


def locate_needle(
    mask: ArrayLike,
    T_patient_pixel: ArrayLike,
    *,
    prior: NeedlePrior | None = None,
    direction_hint: ArrayLike | None = None,
    score: float | None = None,
    tip_offset: TipOffsetTable | None = None,
    b0_patient: ArrayLike = B0_PATIENT_HFS,
    cross_section_points: ArrayLike | None = None,
    through_plane_line: tuple[ArrayLike, ArrayLike] | None = None,
    through_plane_max_mm: float | None = None,
    through_plane_sigma_deg: float | None = None,
    prior_direction_sigma_deg: float | None = None,
    fit_width_tilt: float | None = None,
    max_gap_mm: float | None = None,
) -> NeedleEstimate:
    """Physical entry, tip and axis (patient LPS mm) of the needle in one refined slice's mask.

    ``mask``: bool ``(rows, columns)``, pixel ``(u, v)`` = ``mask[v, u]``. ``T_patient_pixel``: the frame's
    4×4 pixel ``(u, v, w)`` → patient mm (``SlicePose.T_patient_pixel``; column 1 is the readout).

    Keyword arguments:

    * ``prior``: the robot's FK needle; orients the axis (the tip is the end deeper along the insertion
      direction) and enters the confidence. ``direction_hint`` orients when there is no prior.
    * ``score``: the segmentation score of this mask (0..1), a confidence term.
    * ``tip_offset``: the artifact-to-physical table; default the shipped one; pass
      ``TipOffsetTable.zero()`` for the uncorrected artifact ends.
    * ``b0_patient``: B0 direction in patient LPS (default head-first supine, −z).
    * ``cross_section_points``: ``(N, 3)`` needle centres seen in the cross-sections (patient mm); their
      distance from the found axis is a confidence term.
    * ``through_plane_line``: ``(point, direction)`` of the axis from the cross-sections; when given, the
      out-of-plane coordinate of entry and tip is taken from it (the refined slice alone cannot see where
      in its 5 mm slab the needle lies). With ``through_plane_max_mm`` (half the slab thickness), a line
      that passes farther than that from the plane at either end is contradicted by this slice, which sees
      the needle inside its slab, and is not used.
    * ``through_plane_sigma_deg``: the 1-σ direction uncertainty of ``through_plane_line``. When given (and
      the line is used), the in-plane direction is the inverse-variance blend of the mask's centre-line fit
      (its standard error and :data:`FIT_DIRECTION_FLOOR_DEG` in quadrature) and the line's direction
      projected into the slice, in place of the blend with the prior below: two independent measurements
      of the same direction, where the prior's is (mostly) the same cross-section line again.
    * ``prior_direction_sigma_deg``: when given (with a prior), the in-plane direction is the
      inverse-variance blend of the mask's centre-line fit (its standard error from the fit) and the
      prior's direction projected into the slice: a short, wide artifact leans on the kinematics, a long
      thin one on the image.
    * ``fit_width_tilt``: in both blends the fit's σ includes ``atan(fit_width_tilt · width / length)`` of the
      mask (default :data:`FIT_WIDTH_TILT`; 0: the fit's standard error alone).
    """
    T = check_affine(T_patient_pixel, "T_patient_pixel")
    if prior is not None and not isinstance(prior, NeedlePrior):
        raise LocalizationError(f"prior must be a NeedlePrior, got {type(prior).__name__}")
    if score is not None and not (np.isfinite(score) and 0.0 <= float(score) <= 1.0):
        raise LocalizationError(f"score must be in 0..1, got {score}")
    b0 = as_unit(b0_patient, "b0_patient")
    orient: FloatArray | None = None
    if prior is not None:
        orient = prior.direction_patient
    elif direction_hint is not None:
        orient = as_unit(direction_hint, "direction_hint")

    expected = (prior.entry_patient, prior.tip_patient) if prior is not None else None
    line: MaskLine = fit_mask_line(mask, T, orient=orient, max_gap_mm=max_gap_mm, expected_ends=expected)
    a = line.axis_patient
    xs_line: tuple[FloatArray, FloatArray] | None = None
    if through_plane_line is not None:
        xs_line = (as_point(through_plane_line[0], "through_plane_line point"),
                   as_unit(through_plane_line[1], "through_plane_line direction"))
    if through_plane_sigma_deg is not None and not (np.isfinite(through_plane_sigma_deg)
                                                    and through_plane_sigma_deg > 0):
        raise LocalizationError(f"through_plane_sigma_deg must be > 0, got {through_plane_sigma_deg}")
    width_tilt = FIT_WIDTH_TILT if fit_width_tilt is None else float(fit_width_tilt)
    if not (np.isfinite(width_tilt) and width_tilt >= 0):
        raise LocalizationError(f"fit_width_tilt must be finite and >= 0, got {fit_width_tilt}")
    blend: tuple[FloatArray, float] | None = None  # (direction, its σ in rad) the fit is blended with
    if (xs_line is not None and through_plane_sigma_deg is not None and np.isfinite(line.direction_sigma_rad)
            and _line_in_slab(xs_line, line, through_plane_max_mm)):
        blend = (xs_line[1], float(np.radians(through_plane_sigma_deg)))
        fit_sigma = float(np.hypot(np.hypot(line.direction_sigma_rad, np.radians(FIT_DIRECTION_FLOOR_DEG)),
                                   _shape_sigma_rad(line, width_tilt)))
    elif prior is not None and prior_direction_sigma_deg is not None and np.isfinite(line.direction_sigma_rad):
        blend = (prior.direction_patient, float(np.radians(max(prior_direction_sigma_deg, 1e-3))))
        fit_sigma = float(np.hypot(line.direction_sigma_rad, _shape_sigma_rad(line, width_tilt)))
    if blend is not None:
        n_pl = line.normal_patient
        p_in = blend[0] - float(blend[0] @ n_pl) * n_pl
        if float(np.linalg.norm(p_in)) > 0.5:
            p_in = p_in / float(np.linalg.norm(p_in))
            if float(p_in @ a) < 0:
                p_in = -p_in
            phi = float(np.arctan2(float(np.cross(a, p_in) @ n_pl), float(a @ p_in)))  # a → other, about n
            w_fit = 1.0 / max(fit_sigma, 1e-6) ** 2
            w_other = 1.0 / blend[1] ** 2
            R = rotation_about_axis(n_pl, phi * w_other / (w_other + w_fit))
            a_new = R @ a
            line = replace(line, axis_patient=a_new, across_patient=np.cross(n_pl, a_new))
            a = a_new
    art_entry, art_tip = line.start_patient, line.end_patient

    table = tip_offset if tip_offset is not None else default_tip_offset_table()
    read = T[:3, 1] / float(np.linalg.norm(T[:3, 1]))
    ro = readout_relation(read, a)
    theta = angle_to_b0_deg(a, b0)
    off = table.lookup(theta, ro)
    entry = art_entry + off["entry_offset_mm"] * a
    # Nearly parallel to B0 the shaft leaves no artifact: the mask is the tip's bloom, the entry is not seen.
    entry_observed = theta >= float(table.meta.get("min_entry_angle_deg", 0.0))
    if not entry_observed and prior is not None:
        x = prior.entry_patient - art_tip
        entry = art_tip + float(x @ a) * a
    tip = art_tip + off["tip_offset_mm"] * a
    r_perp = read - float(read @ a) * a
    rn = float(np.linalg.norm(r_perp))
    if rn > 0.3:  # the readout has a real component across the needle
        shift = off["lateral_offset_mm"] * (r_perp / rn)
        entry, tip = entry + shift, tip + shift

    fused = False
    out = None if xs_line is None else _onto_line_out_of_plane(xs_line, a, line.normal_patient, (entry, tip))
    if out is not None:
        worst = max(float(np.linalg.norm(out[0] - entry)), float(np.linalg.norm(out[1] - tip)))
        if through_plane_max_mm is None or worst <= float(through_plane_max_mm):
            entry, tip = out[0], out[1]
            fused = True
    seg = tip - entry
    if float(np.linalg.norm(seg)) < 1e-6:
        raise LocalizationError("the located needle has zero length (entry == tip)")
    # The direction is the centre-line fit over the whole mask (better than two end points, each a pixel
    # or so uncertain); when fused, its out-of-plane slope is the cross-section line's.
    axis = a.copy()
    if fused and xs_line is not None:
        n, d = line.normal_patient, xs_line[1]
        axis = a + (float(d @ n) / float(d @ a)) * n
        axis = axis / float(np.linalg.norm(axis))

    # ---------------------------------------------------------------- confidence
    terms: dict[str, float] = {}
    terms["size"] = float(1.0 - np.exp(-line.n_pixels / SIZE_PIXELS))
    ev = line.eigenvalues_mm2
    aspect = float(np.sqrt(ev[0] / max(ev[1], 1e-12))) if ev.size > 1 else 1.0
    terms["linearity"] = float(np.clip((aspect - 1.0) / (ASPECT_FULL - 1.0), 0.0, 1.0))
    if score is not None:
        terms["score"] = float(score)
    if prior is not None:
        ang = float(np.degrees(np.arccos(np.clip(abs(float(axis @ prior.direction_patient)), 0.0, 1.0))))
        d_tip = float(_distance_to_line(tip, prior.entry_patient, prior.direction_patient)[0])
        # Depth along the FK direction: skipped insertion steps make a real difference, so the scale is broad.
        d_depth = abs(float((tip - prior.entry_patient) @ prior.direction_patient) - prior.depth_mm)
        terms["prior"] = (_term_gauss(ang, PRIOR_ANGLE_SIGMA_DEG) * _term_gauss(d_tip, 2.0 * prior.lateral_sigma_mm)
                          * _term_gauss(d_depth, 3.0 * prior.lateral_sigma_mm))
    if cross_section_points is not None:
        C = np.asarray(cross_section_points, dtype=np.float64).reshape(-1, 3)
        if C.shape[0] > 0:
            if not np.all(np.isfinite(C)):
                raise LocalizationError("cross_section_points contain NaN or infinite values")
            dmax = float(_distance_to_line(C, entry, axis).max())
            terms["cross_sections"] = _term_gauss(dmax, CROSS_SECTION_SIGMA_MM)

    return NeedleEstimate(
        entry_patient=entry,
        tip_patient=tip,
        axis_patient=axis,
        confidence=combine_confidence(terms),
        confidence_terms=terms,
        artifact_entry_patient=art_entry,
        artifact_tip_patient=art_tip,
        angle_to_b0_deg=theta,
        readout=ro,
        tip_offset_mm=off["tip_offset_mm"],
        entry_offset_mm=off["entry_offset_mm"],
        lateral_offset_mm=off["lateral_offset_mm"] if rn > 0.3 else 0.0,
        n_pixels=line.n_pixels,
        explained_variance_ratio=line.explained_variance_ratio,
        width_mm=line.width_mm,
        orientation_known=orient is not None,
        score=None if score is None else float(score),
        through_plane_fused=fused,
        entry_observed=entry_observed,
    )
