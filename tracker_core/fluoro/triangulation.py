"""Triangulating points from pixel marks in two or more calibrated C-arm views."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import least_squares

from tracker_core.geometry import FloatArray

from .carm import CArmProjection
from .errors import PlanningError


@dataclass(frozen=True)
class Triangulated:
    """A 3D point from ≥ 2 views."""

    point: FloatArray
    """Patient mm."""
    reprojection_px: FloatArray
    """Per view, distance between the mark and the point's projection (pixels)."""
    ray_gap_mm: float
    """Closest approach of the first two rays (0 when they meet exactly)."""


def triangulate(views: Sequence[CArmProjection], pixels: ArrayLike) -> Triangulated:
    """Point minimising the reprojection error of marks ``pixels`` (one (u, v) per view).

    Linear (DLT) start, then a small nonlinear least-squares polish on the pixel residuals.
    """
    px = np.asarray(pixels, dtype=np.float64)
    if len(views) < 2 or px.shape != (len(views), 2):
        raise PlanningError(f"triangulation needs one (u, v) mark per view for ≥ 2 views, got {px.shape}")
    if not np.all(np.isfinite(px)):
        raise PlanningError("triangulation: a mark is not a finite pixel position")
    rows = []
    for v, (u, w) in zip(views, px, strict=True):
        P = v.P
        rows.append(u * P[2] - P[0])
        rows.append(w * P[2] - P[1])
    A = np.array(rows)
    A /= np.linalg.norm(A[:, :3], axis=1, keepdims=True)
    _, _, Vt = np.linalg.svd(A)
    h = Vt[-1]
    if abs(h[3]) < 1e-12:
        raise PlanningError("triangulation: the rays are parallel (point at infinity)")
    x0 = h[:3] / h[3]

    def resid(x: FloatArray) -> FloatArray:
        return np.concatenate([v.project(x[None])[0] - m for v, m in zip(views, px, strict=True)])

    if not np.all(np.isfinite(resid(x0))):
        raise PlanningError("triangulation: the point lies behind an X-ray source")
    sol = least_squares(resid, x0, method="lm", xtol=1e-12, ftol=1e-12)
    x = sol.x
    r = resid(x).reshape(-1, 2)
    o1, d1 = views[0].rays(px[0:1])
    o2, d2 = views[1].rays(px[1:2])
    from .correspondence import closest_points

    _, gap = closest_points(o1, d1[0], o2, d2[0])
    return Triangulated(point=np.asarray(x, np.float64), reprojection_px=np.linalg.norm(r, axis=1), ray_gap_mm=gap)
