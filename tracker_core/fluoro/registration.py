"""End-effector registration from two C-arm images (the paper's pipeline, end to end).

LoG blobs in each image → rays from the source through each blob → pairwise closest points within a
tolerance as 3D candidates → RANSAC + ICP/Kabsch against the known sphere layout → Levenberg-Marquardt
refinement of the image poses and the end-effector pose → spheres seen in only one image are
re-associated with the refined geometry and the refinement is repeated with them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray

from .blobs import Blob, attenuation_image, detect_blobs, expected_radius_px
from .carm import CArmProjection
from .correspondence import LayoutMatch, match_layout, ray_candidates
from .errors import RegistrationError
from .refine import RefineResult, refine_poses
from .triangulation import triangulate


@dataclass(frozen=True)
class RegistrationResult:
    """Everything a panel or a planner needs from the registration."""

    views: tuple[CArmProjection, CArmProjection]
    """Refined projections of the two images (use these for planning)."""
    views_dicom: tuple[CArmProjection, CArmProjection]
    """The projections as read from the DICOM tags."""
    T_patient_layout: FloatArray
    """End-effector marker frame (= robot frame at home) → patient mm."""
    detections: tuple[tuple[Blob, ...], tuple[Blob, ...]]
    """All size-filtered LoG blobs per image."""
    assignment: np.ndarray
    """(n_spheres, 2) int: blob index per sphere per image, −1 = not seen."""
    sphere_pixels: FloatArray
    """(n_spheres, 2 images, 2) detected (u, v) of each sphere; NaN where not seen."""
    reprojection_px: FloatArray
    """(n_spheres, 2) reprojection residual per sphere per image (pixels); NaN where not seen."""
    residual_mm: FloatArray
    """(n_spheres, 2) the same, scaled to mm at the sphere (pixel size / magnification)."""
    fre_mm: FloatArray
    """(n_spheres,) sphere triangulated from both refined views vs the fitted layout (mm); NaN if seen in one."""
    rms_mm: float
    """Registration RMS: RMS of ``fre_mm`` over spheres seen in both images."""
    rms_px: float
    """RMS reprojection error (pixels) over all observations."""
    ransac: LayoutMatch
    refine: RefineResult
    n_spheres_matched: int
    layout_mm: FloatArray
    """(n_spheres, 3) the sphere layout registered (end-effector frame, mm)."""

    def sphere_positions_patient(self) -> FloatArray:
        """(n_spheres, 3) fitted sphere centres in patient mm."""
        T = self.T_patient_layout
        out: FloatArray = self.layout_mm @ T[:3, :3].T + T[:3, 3]
        return out

    def to_dict(self) -> dict[str, object]:
        """JSON-ready summary (units in keys)."""
        return {
            "registration_rms_mm": self.rms_mm,
            "reprojection_rms_px": self.rms_px,
            "per_sphere_fre_mm": [None if not math.isfinite(x) else x for x in self.fre_mm.tolist()],
            "per_sphere_residual_mm": [
                [None if not math.isfinite(x) else x for x in r] for r in self.residual_mm.tolist()
            ],
            "n_spheres_matched": self.n_spheres_matched,
            "ransac_rms_mm": self.ransac.rms_mm,
            "view_corrections_deg_mm": [list(c) for c in self.refine.view_corrections],
            "T_patient_robot": self.T_patient_layout.tolist(),
        }


def detect_spheres(
    intensity: ArrayLike,
    view: CArmProjection,
    diameter_mm: float,
    *,
    radius_tol: float = 0.35,
    roi: tuple[int, int, int, int] | None = None,
    min_contrast: float = 0.8,
) -> list[Blob]:
    """LoG blobs whose size matches a ``diameter_mm`` sphere at the view's SID/SOD magnification."""
    att = attenuation_image(intensity)
    return detect_blobs(
        att, expected_radius_px(view, diameter_mm), radius_tol=radius_tol, roi=roi, min_contrast=min_contrast
    )


def register_end_effector(
    views: Sequence[CArmProjection],
    layout_mm: ArrayLike,
    *,
    images: Sequence[ArrayLike] | None = None,
    detections: Sequence[Sequence[Blob]] | None = None,
    sphere_diameter_mm: float = 5.0,
    gap_tol_mm: float = 10.0,
    distance_tol_mm: float = 3.0,
    inlier_tol_mm: float = 4.0,
    reassociate_tol: float = 0.5,
    refine_intrinsics: bool = False,
    rng: np.random.Generator | None = None,
) -> RegistrationResult:
    """Register the sphere layout (robot/end-effector frame, mm) from two views.

    Give either ``images`` (MONOCHROME2 intensities, ``[row, column]``) or precomputed ``detections``.
    Raises :class:`RegistrationError` for a single image or fewer than three spheres.
    ``reassociate_tol`` is the fraction of the sphere radius within which a one-view detection is adopted.
    """
    if len(views) != 2:
        raise RegistrationError(f"registration needs exactly two C-arm views, got {len(views)}")
    L = np.asarray(layout_mm, float)
    if detections is None:
        if images is None or len(images) != 2:
            raise RegistrationError(f"registration needs two images, got {0 if images is None else len(images)}")
        dets = [detect_spheres(im, v, sphere_diameter_mm) for im, v in zip(images, views, strict=True)]
    else:
        if len(detections) != 2:
            raise RegistrationError(f"registration needs detections for two images, got {len(detections)}")
        dets = [list(d) for d in detections]
    for j, d in enumerate(dets):
        if len(d) < 3:
            raise RegistrationError(
                f"fewer than three spheres found in image {j + 1} ({views[j].source or 'view'}): {len(d)} blob(s) "
                f"of the expected {sphere_diameter_mm} mm size; need ≥ 3 of the {len(L)} end-effector spheres"
            )
    oa, da = views[0].rays(np.array([b.uv for b in dets[0]]))
    ob, db = views[1].rays(np.array([b.uv for b in dets[1]]))
    cands = ray_candidates(oa, da, ob, db, gap_tol_mm)
    match = match_layout(cands, L, distance_tol_mm=distance_tol_mm, inlier_tol_mm=inlier_tol_mm, rng=rng)
    assign = np.asarray(match.blob_indices(), dtype=np.int64)
    obs = _observations(assign, dets)
    ref = refine_poses(views, match.T_patient_layout, L, obs, refine_intrinsics=refine_intrinsics)
    # adopt detections of spheres unmatched in one (or both) image(s), now that the geometry is refined
    radius = [expected_radius_px(v, sphere_diameter_mm) for v in views]
    pts = L @ ref.T_patient_layout[:3, :3].T + ref.T_patient_layout[:3, 3]
    changed = False
    for j, v in enumerate(ref.views):
        used = {int(i) for i in assign[:, j] if i >= 0}
        pr = v.project(pts)
        for k in range(len(L)):
            if assign[k, j] >= 0 or not np.all(np.isfinite(pr[k])):
                continue
            best, bd = -1, reassociate_tol * radius[j]
            for i, blob in enumerate(dets[j]):
                dist = float(np.hypot(blob.u - pr[k, 0], blob.v - pr[k, 1]))
                if i not in used and dist < bd:
                    best, bd = i, dist
            if best >= 0:
                assign[k, j] = best
                used.add(best)
                changed = True
    if changed:
        obs = _observations(assign, dets)
        ref = refine_poses(views, match.T_patient_layout, L, obs, refine_intrinsics=refine_intrinsics)
    T = ref.T_patient_layout
    pts = L @ T[:3, :3].T + T[:3, 3]
    res_mm = np.full((len(L), 2), np.nan)
    for j, v in enumerate(ref.views):
        res_mm[:, j] = ref.reprojection_px[:, j] * v.pixel_size_at_mm(pts)
    fre = np.full(len(L), np.nan)
    for k in range(len(L)):
        if np.all(assign[k] >= 0):
            tri = triangulate(ref.views, obs[k])
            fre[k] = float(np.linalg.norm(tri.point - pts[k]))
    both = np.isfinite(fre)
    rms_mm = float(np.sqrt(np.mean(fre[both] ** 2))) if both.any() else math.nan
    n_matched = int(np.sum(np.any(assign >= 0, axis=1)))
    return RegistrationResult(
        views=(ref.views[0], ref.views[1]),
        views_dicom=(views[0], views[1]),
        T_patient_layout=T,
        detections=(tuple(dets[0]), tuple(dets[1])),
        assignment=assign,
        sphere_pixels=obs,
        reprojection_px=ref.reprojection_px,
        residual_mm=res_mm,
        fre_mm=fre,
        rms_mm=rms_mm,
        rms_px=ref.rms_px,
        ransac=match,
        refine=ref,
        n_spheres_matched=n_matched,
        layout_mm=L,
    )


def _observations(assign: np.ndarray, dets: Sequence[Sequence[Blob]]) -> FloatArray:
    obs = np.full((assign.shape[0], 2, 2), np.nan)
    for k in range(assign.shape[0]):
        for j in range(2):
            if assign[k, j] >= 0:
                obs[k, j] = dets[j][int(assign[k, j])].uv
    return obs
