"""Planning on two registered C-arm images: epipolar lines, triangulated entry / target, overlays.

The operator marks a point in one image; the epipolar line in the other image (the projection of
that point's back-projection ray) is where its partner must lie; the partner is marked (snapped onto
the line) and the 3D point triangulated. Everything an image panel draws comes out as pixel
polylines ``(N, 2)`` of (u, v) = (column, row), clipped to the image.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray

from .carm import CArmProjection
from .errors import PlanningError
from .triangulation import Triangulated, triangulate


def fundamental_matrix(view_a: CArmProjection, view_b: CArmProjection) -> FloatArray:
    """F with ``x_bᵀ F x_a = 0`` for corresponding homogeneous pixels (Hartley & Zisserman 9.2.2)."""
    Pa, Pb = view_a.P, view_b.P
    C = np.append(view_a.source_patient, 1.0)
    e = Pb @ C
    ex = np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])
    F: FloatArray = ex @ Pb @ np.linalg.pinv(Pa)
    return F / np.linalg.norm(F)


def epipolar_line(view_a: CArmProjection, view_b: CArmProjection, pixel_a: ArrayLike) -> FloatArray:
    """Line ``(a, b, c)`` in image b, ``a·u + b·v + c = 0`` with ``a² + b² = 1``, for a mark in image a."""
    x = np.append(np.asarray(pixel_a, float).reshape(2), 1.0)
    line = fundamental_matrix(view_a, view_b) @ x
    n = math.hypot(line[0], line[1])
    if n < 1e-15:
        raise PlanningError("epipolar line undefined: the mark is the epipole")
    return np.asarray(line / n, dtype=np.float64)


def clip_line_to_image(line: ArrayLike, columns: int, rows: int) -> FloatArray | None:
    """The segment ``[[u0, v0], [u1, v1]]`` of an image line inside the pixel rectangle, or None."""
    a, b, c = np.asarray(line, float)
    lo_u, hi_u, lo_v, hi_v = -0.5, columns - 0.5, -0.5, rows - 0.5
    pts = []
    if abs(b) > 1e-12:
        for u in (lo_u, hi_u):
            v = -(a * u + c) / b
            if lo_v - 1e-9 <= v <= hi_v + 1e-9:
                pts.append((u, v))
    if abs(a) > 1e-12:
        for v in (lo_v, hi_v):
            u = -(b * v + c) / a
            if lo_u - 1e-9 <= u <= hi_u + 1e-9:
                pts.append((u, v))
    uniq: list[tuple[float, float]] = []
    for p in pts:
        if all(math.hypot(p[0] - q[0], p[1] - q[1]) > 1e-6 for q in uniq):
            uniq.append(p)
    if len(uniq) < 2:
        return None
    arr = np.array(uniq)
    d = np.linalg.norm(arr[:, None] - arr[None], axis=2)
    i, j = np.unravel_index(int(np.argmax(d)), d.shape)
    return np.array([arr[i], arr[j]])


def epipolar_segment(view_a: CArmProjection, view_b: CArmProjection, pixel_a: ArrayLike) -> FloatArray | None:
    """The epipolar line of a mark in image a, clipped to image b: ``(2, 2)`` pixels or None if it misses."""
    return clip_line_to_image(epipolar_line(view_a, view_b, pixel_a), view_b.columns, view_b.rows)


def snap_to_line(line: ArrayLike, pixel: ArrayLike) -> FloatArray:
    """Foot of the perpendicular from ``pixel`` onto the image line (a, b, c) (a² + b² = 1)."""
    a, b, c = np.asarray(line, float)
    p = np.asarray(pixel, float).reshape(2)
    d = a * p[0] + b * p[1] + c
    return np.asarray(p - d * np.array([a, b]), dtype=np.float64)


def project_polyline(view: CArmProjection, points_patient: ArrayLike, *, samples_per_segment: int = 16) -> FloatArray:
    """Project a 3D polyline (patient mm) into pixels; segments are resampled (a line stays a line under a
    pinhole, but resampling keeps clipping simple) and points behind the source are dropped (NaN row breaks)."""
    P = np.atleast_2d(np.asarray(points_patient, float))
    if len(P) < 2:
        return view.project(P)
    t = np.linspace(0.0, 1.0, samples_per_segment, endpoint=False)
    dense = [P[i] + (P[i + 1] - P[i]) * t[:, None] for i in range(len(P) - 1)]
    pts = np.vstack([*dense, P[-1:]])
    return view.project(pts)


@dataclass(frozen=True)
class PlannedPath:
    """A planned needle path from marks in two images, in patient mm."""

    entry_patient: FloatArray
    target_patient: FloatArray
    entry: Triangulated
    target: Triangulated
    marks_px: FloatArray
    """(2 points [entry, target], 2 views, 2) the marks used (after snapping to epipolar lines)."""

    @property
    def direction_patient(self) -> FloatArray:
        d = self.target_patient - self.entry_patient
        return np.asarray(d / np.linalg.norm(d), dtype=np.float64)

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(self.target_patient - self.entry_patient))


def plan_from_marks(
    views: Sequence[CArmProjection],
    entry_px: ArrayLike,
    target_px: ArrayLike,
    *,
    snap: bool = True,
    max_ray_gap_mm: float = 3.0,
    min_length_mm: float = 5.0,
) -> PlannedPath:
    """Entry and target from marks ``[[u, v] in view 0, [u, v] in view 1]`` each.

    With ``snap`` the second image's marks are moved onto the epipolar lines of the first image's marks
    (what the panel shows the operator). Refuses marks whose rays miss by more than ``max_ray_gap_mm``.
    """
    if len(views) != 2:
        raise PlanningError(f"planning needs the two registered views, got {len(views)}")
    marks = np.array([np.asarray(entry_px, float), np.asarray(target_px, float)])
    if marks.shape != (2, 2, 2) or not np.all(np.isfinite(marks)):
        raise PlanningError(f"entry and target marks must each be [[u, v], [u, v]] finite pixels, got {marks.shape}")
    for name, m in zip(("entry", "target"), marks, strict=True):
        for j, v in enumerate(views):
            if not v.in_image(m[j : j + 1])[0]:
                raise PlanningError(f"{name} mark {m[j].tolist()} lies outside image {j + 1} ({v.columns}x{v.rows})")
    if snap:
        for i in range(2):
            marks[i, 1] = snap_to_line(epipolar_line(views[0], views[1], marks[i, 0]), marks[i, 1])
    tri = [triangulate(views, marks[i]) for i in range(2)]
    for name, t in zip(("entry", "target"), tri, strict=True):
        if t.ray_gap_mm > max_ray_gap_mm:
            raise PlanningError(
                f"{name}: the two marks' rays miss each other by {t.ray_gap_mm:.1f} mm "
                f"(> {max_ray_gap_mm} mm): they do not mark the same point"
            )
    length = float(np.linalg.norm(tri[1].point - tri[0].point))
    if length < min_length_mm:
        raise PlanningError(f"entry and target are only {length:.1f} mm apart (need ≥ {min_length_mm} mm)")
    return PlannedPath(
        entry_patient=tri[0].point, target_patient=tri[1].point, entry=tri[0], target=tri[1], marks_px=marks
    )


def overlays_for_views(
    views: Sequence[CArmProjection], polylines_patient: Mapping[str, ArrayLike]
) -> list[dict[str, FloatArray]]:
    """Project named 3D polylines (patient mm) into each view: one ``{name: (N, 2) pixels}`` per view."""
    return [{name: project_polyline(v, pts) for name, pts in polylines_patient.items()} for v in views]
