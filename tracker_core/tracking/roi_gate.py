"""ROI gating in patient mm: keep only detections near where the kinematic prior says the needle is.

The paper's false-positive filter (its step 4). A cross-section detection must have its centre within the
margin of the point where the predicted needle crosses that slice; a refined-slice detection must have
most of its pixels within the margin of the predicted needle segment (extended by the margin at both
ends, so a deeper-than-predicted tip is kept). Distances are 3D, in the patient frame, so they do not
depend on the slice's in-plane orientation.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from tracker_core.geometry import FloatArray
from tracker_core.localization import mask_points_patient

from .slice_planner import NeedleLine


class DetectionLike(Protocol):
    """What the tracker needs of a segmenter's detection (tracker_core.segmentation.Detection)."""

    @property
    def mask(self) -> NDArray[np.bool_]: ...

    @property
    def score(self) -> float: ...


def line_plane_intersection(needle: NeedleLine, T_patient_pixel: FloatArray) -> FloatArray | None:
    """Where the needle's (infinite) line crosses the slice plane; None if it runs within 5° of the plane."""
    n = np.cross(T_patient_pixel[:3, 0], T_patient_pixel[:3, 1])
    n = n / float(np.linalg.norm(n))
    d = needle.direction_patient
    dn = float(d @ n)
    if abs(dn) < np.sin(np.radians(5.0)):
        return None
    s = float((T_patient_pixel[:3, 3] - needle.entry_patient) @ n) / dn
    out: FloatArray = needle.point_at(s)
    return out


def distance_to_segment(P: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Distances (mm) of points ``(N, 3)`` from the segment ``a``–``b``."""
    ab = b - a
    L2 = float(ab @ ab)
    t = np.zeros(P.shape[0]) if L2 < 1e-12 else np.clip(((P - a) @ ab) / L2, 0.0, 1.0)
    out: FloatArray = np.linalg.norm(P - (a + t[:, None] * ab[None, :]), axis=1)
    return out


def pixel_of(T_patient_pixel: FloatArray, P: FloatArray) -> FloatArray:
    """Pixel ``(u, v)`` (column, row) of patient points ``P`` ``(N, 3)`` projected onto the slice plane."""
    A = T_patient_pixel[:3, :2]
    uv, *_ = np.linalg.lstsq(A, (np.atleast_2d(P) - T_patient_pixel[:3, 3]).T, rcond=None)
    out: FloatArray = np.asarray(uv.T, dtype=np.float64)
    return out


def roi_window(T_patient_pixel: FloatArray, shape: tuple[int, int], needle: NeedleLine, kind: str,
               margin_mm: float) -> tuple[int, int, int, int] | None:
    """The part of a slice the segmenter needs to see for the ROI gate: the box ``(row_start, row_stop,
    col_start, col_stop)`` around where the predicted needle crosses the slice (``"axial"``) or around the
    predicted needle extended by ``margin_mm`` at both ends (``"refined"``), grown by twice ``margin_mm`` (so a
    detection the gate keeps lies inside it, whole). None (the whole slice) when the needle runs within 5° of an
    axial slice's plane."""
    if kind == "axial":
        p = line_plane_intersection(needle, T_patient_pixel)
        if p is None:
            return None
        pts = p[None, :]
    else:
        pts = np.stack([needle.point_at(-margin_mm), needle.point_at(needle.depth_mm + margin_mm)])
    uv = pixel_of(T_patient_pixel, pts)
    spacing = min(float(np.linalg.norm(T_patient_pixel[:3, 0])), float(np.linalg.norm(T_patient_pixel[:3, 1])))
    grow = 2.0 * margin_mm / spacing
    h, w = shape
    c0, c1 = int(np.floor(uv[:, 0].min() - grow)), int(np.ceil(uv[:, 0].max() + grow)) + 1
    r0, r1 = int(np.floor(uv[:, 1].min() - grow)), int(np.ceil(uv[:, 1].max() + grow)) + 1
    r0, r1, c0, c1 = max(r0, 0), min(r1, h), max(c0, 0), min(c1, w)
    if r0 >= r1 or c0 >= c1:
        return None  # the prediction lies off this slice: let the segmenter see all of it
    return r0, r1, c0, c1


def gate_cross_section(detections: Sequence[DetectionLike], T_patient_pixel: FloatArray, needle: NeedleLine,
                       margin_mm: float) -> tuple[DetectionLike, FloatArray] | None:
    """The detection within ``margin_mm`` of the predicted crossing that best combines score and closeness
    (``score · exp(−½ (d / (margin/2))²)``), and its centre; None if none is within the margin.

    A cross-section of a breast is full of dark, compact structures; closeness to where the robot put the
    needle is the stronger evidence, so the nearest plausible detection wins over a slightly higher score.
    """
    p = line_plane_intersection(needle, T_patient_pixel)
    best: tuple[float, DetectionLike, FloatArray] | None = None
    for det in detections:
        if not det.mask.any():
            continue
        c = mask_points_patient(det.mask, T_patient_pixel).mean(axis=0)
        d = 0.0 if p is None else float(np.linalg.norm(c - p))
        if d > margin_mm:
            continue
        merit = float(det.score) * float(np.exp(-0.5 * (d / (0.5 * margin_mm)) ** 2))
        if best is None or merit > best[0]:
            best = (merit, det, c)
    return None if best is None else (best[1], best[2])


def gate_refined(detections: Sequence[DetectionLike], T_patient_pixel: FloatArray, needle: NeedleLine,
                 margin_mm: float, min_inside_fraction: float = 0.5) -> DetectionLike | None:
    """The best detection with at least ``min_inside_fraction`` of its pixels near the predicted needle."""
    a = needle.point_at(-margin_mm)
    b = needle.point_at(needle.depth_mm + margin_mm)
    for det in detections:
        if not det.mask.any():
            continue
        P = mask_points_patient(det.mask, T_patient_pixel)
        inside = float(np.mean(distance_to_segment(P, a, b) <= margin_mm))
        if inside >= min_inside_fraction:
            return det
    return None
