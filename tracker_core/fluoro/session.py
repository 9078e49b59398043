"""The state of one two-view fluoroscopy planning session: what a console panel draws and edits.

A panel (not built yet) only has to show the two images and draw :meth:`FluoroSession.overlays`:
per image, named pixel polylines / point sets — detected blobs, matched and reprojected spheres,
epipolar lines of the marks made in the other image, the planned path, and any 3D polylines the caller
adds (the robot's guide line and reachability from ``robot_link.isys1``, mapped to patient mm).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray

from .carm import CArmProjection, load_views
from .dicom_tags import read_intensity
from .errors import PlanningError, RegistrationError
from .planning import PlannedPath, epipolar_line, epipolar_segment, plan_from_marks, project_polyline, snap_to_line
from .registration import RegistrationResult, register_end_effector

PointName = Literal["entry", "target"]


@dataclass
class FluoroSession:
    """Two images, their geometry, the registration and the operator's marks."""

    images: list[FloatArray]
    """MONOCHROME2 intensities ``[row, column]``, one per view."""
    views_dicom: list[CArmProjection]
    registration: RegistrationResult | None = None
    marks: dict[PointName, list[FloatArray | None]] = field(
        default_factory=lambda: {"entry": [None, None], "target": [None, None]}
    )
    """Pixel marks per point per image (None = not marked yet)."""
    plan: PlannedPath | None = None

    @classmethod
    def from_dicom(cls, paths: Sequence[str | os.PathLike[str]]) -> FluoroSession:
        views = load_views(list(paths))
        if len(views) != 2:
            raise RegistrationError(f"a fluoroscopy session takes two images, got {len(views)}")
        return cls(images=[read_intensity(p) for p in paths], views_dicom=views)

    @property
    def views(self) -> list[CArmProjection]:
        """Refined views once registered, else the DICOM ones."""
        return list(self.registration.views) if self.registration is not None else list(self.views_dicom)

    def register(self, layout_mm: ArrayLike, sphere_diameter_mm: float = 5.0, **kwargs: Any) -> RegistrationResult:
        self.registration = register_end_effector(
            self.views_dicom, layout_mm, images=self.images, sphere_diameter_mm=sphere_diameter_mm, **kwargs
        )
        self.plan = None
        return self.registration

    def mark(self, name: PointName, image_index: int, uv: ArrayLike, *, snap_to_epipolar: bool = True) -> FloatArray:
        """Record a mark; if the other image already holds this point's mark, snap onto its epipolar line."""
        if name not in self.marks:
            raise PlanningError(f"unknown point {name!r}: use 'entry' or 'target'")
        if image_index not in (0, 1):
            raise PlanningError(f"image index must be 0 or 1, got {image_index}")
        p = np.asarray(uv, dtype=np.float64).reshape(2)
        other = self.marks[name][1 - image_index]
        if snap_to_epipolar and other is not None:
            v = self.views
            p = snap_to_line(epipolar_line(v[1 - image_index], v[image_index], other), p)
        self.marks[name][image_index] = p
        self.plan = None
        return p

    def make_plan(self) -> PlannedPath:
        """Triangulate entry and target from the four marks (needs the registration)."""
        if self.registration is None:
            raise PlanningError("register the end-effector before planning: the refined geometry is needed")
        missing = [f"{n} in image {j + 1}" for n, ms in self.marks.items() for j, m in enumerate(ms) if m is None]
        if missing:
            raise PlanningError("marks missing: " + ", ".join(missing))
        e = np.array(self.marks["entry"], dtype=np.float64)
        t = np.array(self.marks["target"], dtype=np.float64)
        self.plan = plan_from_marks(self.views, e, t, snap=False)
        return self.plan

    def overlays(self, extra_polylines_patient: Mapping[str, ArrayLike] | None = None) -> list[dict[str, Any]]:
        """Per image, everything to draw, in pixels (u, v) = (column, row):

        ``detected_blobs`` (N, 2) and ``blob_radius_px`` (N,); ``spheres_matched`` (n_spheres, 2, NaN if
        unseen); ``spheres_projected`` (the fitted layout reprojected); ``marks`` {name: (2,) or None};
        ``epipolar_lines`` {name: (2, 2) segment of the other image's mark, or None}; ``planned_path``
        (M, 2) entry → target; and each of ``extra_polylines_patient`` (3D, patient mm) projected.
        """
        views = self.views
        out: list[dict[str, Any]] = []
        for j, v in enumerate(views):
            d: dict[str, Any] = {"image_shape": (v.rows, v.columns)}
            if self.registration is not None:
                reg = self.registration
                dets = reg.detections[j]
                d["detected_blobs"] = np.array([b.uv for b in dets]).reshape(-1, 2)
                d["blob_radius_px"] = np.array([b.radius_px for b in dets])
                d["spheres_matched"] = reg.sphere_pixels[:, j]
                d["spheres_projected"] = v.project(reg.sphere_positions_patient())
            d["marks"] = {n: (None if (m := ms[j]) is None else m.copy()) for n, ms in self.marks.items()}
            epi: dict[str, FloatArray | None] = {}
            for n, ms in self.marks.items():
                other = ms[1 - j]
                epi[n] = None if other is None else epipolar_segment(views[1 - j], v, other)
            d["epipolar_lines"] = epi
            if self.plan is not None:
                d["planned_path"] = project_polyline(v, np.array([self.plan.entry_patient, self.plan.target_patient]))
            for name, pts in (extra_polylines_patient or {}).items():
                d[name] = project_polyline(v, pts)
            out.append(d)
        return out
