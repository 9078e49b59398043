"""The region-of-interest filter of the paper: drop detections where the robot cannot have put the needle.

The tracker knows from the robot's kinematics (forward kinematics plus the worst-case stepper slip) where the
needle can be. It hands this module that region in the slice's pixel frame: a polygon, a mask, or the
predicted needle segment with a margin; detections whose mask lies mostly outside are dropped. This module
knows nothing about robots (``tracker_core`` never imports ``robot_link``); it only does the pixel geometry.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from tracker_core.geometry import invert_affine, transform_points

from .detections import Detection


class RoiError(ValueError):
    """An ROI that cannot be used (wrong shape, degenerate polygon, non-finite points)."""


@dataclass(frozen=True, eq=False)
class RegionOfInterest:
    """A bool mask of allowed pixels (rows, columns) and the overlap a detection needs to be kept."""

    mask: NDArray[np.bool_]
    """Allowed pixels; ``mask[v, u]``."""
    min_inside_fraction: float = 0.5
    """A detection is kept if at least this fraction of its mask pixels lie in the ROI."""

    def __post_init__(self) -> None:
        m = np.asarray(self.mask)
        if m.ndim != 2 or m.dtype != np.bool_:
            raise RoiError(f"ROI mask must be a 2D bool array, got {m.dtype} {m.shape}")
        if not 0.0 < self.min_inside_fraction <= 1.0:
            raise RoiError(f"min_inside_fraction must be in (0, 1], got {self.min_inside_fraction}")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_polygon(cls, vertices_pixel: ArrayLike, shape: tuple[int, int],
                     min_inside_fraction: float = 0.5) -> RegionOfInterest:
        """Polygon with vertices ``(u, v)`` in pixels (column, row), filled, for an image of ``shape``."""
        pts = _points(vertices_pixel, "polygon vertices")
        if pts.shape[0] < 3:
            raise RoiError(f"a polygon needs at least 3 vertices, got {pts.shape[0]}")
        canvas = np.zeros(shape, dtype=np.uint8)
        cv2.fillPoly(canvas, [np.round(pts * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
        return cls(canvas.astype(bool), min_inside_fraction)

    @classmethod
    def from_segment(cls, start_pixel: ArrayLike, end_pixel: ArrayLike, margin_px: float,
                     shape: tuple[int, int], min_inside_fraction: float = 0.5) -> RegionOfInterest:
        """All pixels within ``margin_px`` of the segment ``start``–``end`` (``(u, v)`` pixels): a capsule.

        A zero-length segment gives a disc (an axial slice's predicted cross-section).
        """
        p = _points(np.vstack([np.asarray(start_pixel, dtype=float), np.asarray(end_pixel, dtype=float)]),
                    "segment end points")
        if not margin_px > 0:
            raise RoiError(f"margin_px must be positive, got {margin_px}")
        vv, uu = np.mgrid[0:shape[0], 0:shape[1]]
        q = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(float)
        a, b = p[0], p[1]
        ab = b - a
        L2 = float(ab @ ab)
        t = np.zeros(q.shape[0]) if L2 < 1e-12 else np.clip(((q - a) @ ab) / L2, 0.0, 1.0)
        d = np.linalg.norm(q - (a + t[:, None] * ab), axis=1)
        return cls((d <= margin_px).reshape(shape), min_inside_fraction)

    @classmethod
    def from_patient_segment(cls, start_patient: ArrayLike, end_patient: ArrayLike, margin_mm: float,
                             T_patient_pixel: ArrayLike, shape: tuple[int, int], spacing: ArrayLike,
                             min_inside_fraction: float = 0.5) -> RegionOfInterest:
        """The predicted needle (patient LPS mm) projected into the slice, with a margin in mm.

        ``T_patient_pixel`` maps pixel ``(u, v, w)`` to patient mm (``SlicePose.T_patient_pixel``);
        ``spacing`` is ``(row_spacing, column_spacing)`` mm, used to turn the margin into pixels (the smaller
        spacing, so the region is never narrower than asked).
        """
        T_pixel_patient = invert_affine(np.asarray(T_patient_pixel, dtype=np.float64))
        ends = transform_points(T_pixel_patient, np.vstack([np.asarray(start_patient, dtype=float),
                                                            np.asarray(end_patient, dtype=float)]))
        sp = np.asarray(spacing, dtype=float).reshape(-1)
        if sp.shape != (2,) or np.any(sp <= 0):
            raise RoiError(f"spacing must be (row_spacing, column_spacing) > 0, got {sp.tolist()}")
        return cls.from_segment(ends[0, :2], ends[1, :2], margin_mm / float(sp.min()), shape,
                                min_inside_fraction)

    # ------------------------------------------------------------------ use
    def inside_fraction(self, det: Detection) -> float:
        if det.mask.shape != self.mask.shape:
            raise RoiError(f"detection mask shape {det.mask.shape} != ROI shape {self.mask.shape}")
        n = det.area_px
        return float(np.count_nonzero(det.mask & self.mask)) / n if n else 0.0

    def filter(self, detections: Sequence[Detection]) -> list[Detection]:
        """The detections with at least ``min_inside_fraction`` of their pixels in the ROI, order kept."""
        return [d for d in detections if self.inside_fraction(d) >= self.min_inside_fraction]


def _points(a: ArrayLike, name: str) -> NDArray[np.float64]:
    pts = np.asarray(a, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise RoiError(f"{name} must be an (N, 2) array of (u, v) pixels, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise RoiError(f"{name} contain NaN or infinite values")
    return pts
