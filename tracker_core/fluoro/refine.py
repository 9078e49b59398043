"""Levenberg-Marquardt refinement of the image poses and the end-effector pose (paper 001).

Unknowns: for each image a 6-vector (rotation vector ω about the nominal isocentre, translation t,
in patient axes) applied to its DICOM pose — the natural coordinates of C-arm flex (an angle error is a
rotation about the isocentre, an SOD or sag error a translation) — and a 6-vector for the
end-effector pose (rotation about the layout centroid, translation). Residuals: reprojection errors of
the matched spheres (pixels / ``sigma_px``) and weak priors holding each image near its DICOM pose
(``ω/σ_rot``, ``t/σ_trans``). The priors only fix the gauge (moving everything rigidly changes no
reprojection) and keep a three-sphere case determined; the relative geometry comes from the images.
Solved with ``scipy.optimize.least_squares(method="lm")`` (MINPACK).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from tracker_core.geometry import FloatArray, invert_transform

from .carm import CArmProjection
from .errors import RegistrationError


@dataclass(frozen=True)
class RefineResult:
    """Outcome of :func:`refine_poses`."""

    views: tuple[CArmProjection, ...]
    """Refined projections (same intrinsics, new ``T_camera_patient``)."""
    T_patient_layout: FloatArray
    """Refined end-effector (layout frame) pose in patient mm."""
    reprojection_px: FloatArray
    """(n_spheres, n_views) reprojection error in pixels after refinement; NaN where not observed."""
    initial_reprojection_px: FloatArray
    """The same before refinement."""
    rms_px: float
    initial_rms_px: float
    view_corrections: tuple[tuple[float, float], ...]
    """Per view: (rotation °, translation mm) applied to the DICOM pose."""
    n_evaluations: int
    success: bool
    message: str


def _exp_about(omega: FloatArray, t: FloatArray, center: FloatArray) -> FloatArray:
    """Trans(center + t) · R(ω) · Trans(−center) as a 4×4 (patient frame)."""
    R = Rotation.from_rotvec(omega).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = center + t - R @ center
    return T


def _isocentre(view: CArmProjection) -> FloatArray:
    return np.asarray(view.source_patient + view.sod_mm * view.central_ray_patient, dtype=np.float64)


def reprojection_errors(
    views: Sequence[CArmProjection], T_patient_layout: ArrayLike, layout_mm: ArrayLike, observed_px: ArrayLike
) -> FloatArray:
    """(n_spheres, n_views) pixel distance between projected layout spheres and observations (NaN = none)."""
    L = np.asarray(layout_mm, float)
    T = np.asarray(T_patient_layout, float)
    obs = np.asarray(observed_px, float)
    pts = L @ T[:3, :3].T + T[:3, 3]
    out = np.full((len(L), len(views)), np.nan)
    for j, v in enumerate(views):
        pr = v.project(pts)
        out[:, j] = np.linalg.norm(pr - obs[:, j], axis=1)
    return out


def refine_poses(
    views: Sequence[CArmProjection],
    T_patient_layout: ArrayLike,
    layout_mm: ArrayLike,
    observed_px: ArrayLike,
    *,
    sigma_px: float = 0.3,
    sigma_rot_deg: float = 2.0,
    sigma_trans_mm: float = 10.0,
    refine_views: bool = True,
    refine_intrinsics: bool = False,
    sigma_principal_px: float = 5.0,
    sigma_focal_rel: float = 0.005,
) -> RefineResult:
    """Minimise reprojection error over the image poses and the layout pose.

    ``observed_px`` is ``(n_spheres, n_views, 2)`` with NaN where a sphere was not detected in a view.
    With ``refine_views=False`` only the layout pose moves (a check of how much the images needed).
    ``refine_intrinsics`` also frees each image's principal point (prior ``sigma_principal_px``) and focal
    length (relative prior ``sigma_focal_rel``): 3 more unknowns per image, for detector shift / SID error.
    """
    L = np.asarray(layout_mm, float)
    obs = np.asarray(observed_px, float)
    nv = len(views)
    if obs.shape != (len(L), nv, 2):
        raise ValueError(f"observed_px must be (n_spheres={len(L)}, n_views={nv}, 2), got {obs.shape}")
    seen = np.all(np.isfinite(obs), axis=2)
    n_obs = int(seen.sum())
    n_view = (6 if refine_views else 0) + (3 if refine_intrinsics else 0)
    n_params = n_view * nv + 6
    if n_obs < 3 or np.any(seen.sum(axis=0) < 2):
        raise RegistrationError(
            f"too few sphere detections to refine: {seen.sum(axis=0).tolist()} per view (need ≥ 2 per view, ≥ 3 total)"
        )
    T0 = np.asarray(T_patient_layout, float)
    c_layout = (L @ T0[:3, :3].T + T0[:3, 3]).mean(axis=0)
    isos = [_isocentre(v) for v in views]
    T_pc0 = [v.T_patient_camera for v in views]
    sr, st = math.radians(sigma_rot_deg), sigma_trans_mm

    def unpack(x: FloatArray) -> tuple[list[CArmProjection], FloatArray]:
        vs = []
        for j, v in enumerate(views):
            xv = x[n_view * j : n_view * (j + 1)]
            if refine_views:
                D = _exp_about(xv[0:3], xv[3:6], isos[j])
                v = v.with_pose(invert_transform(D @ T_pc0[j]))
            if refine_intrinsics:
                k = xv[-3:]
                K = v.K.copy()
                K[0, 2] += k[0]
                K[1, 2] += k[1]
                K[0, 0] *= math.exp(k[2])
                K[1, 1] *= math.exp(k[2])
                v = replace(v, K=K)
            vs.append(v)
        xr = x[-6:]
        T = _exp_about(xr[:3], xr[3:], c_layout) @ T0
        return vs, T

    def resid(x: FloatArray) -> FloatArray:
        vs, T = unpack(x)
        pts = L @ T[:3, :3].T + T[:3, 3]
        parts = []
        for j, v in enumerate(vs):
            pr = v.project(pts[seen[:, j]])
            r = (pr - obs[seen[:, j], j]) / sigma_px
            parts.append(np.nan_to_num(r, nan=1e4).ravel())
        for j in range(nv):
            xv = x[n_view * j : n_view * (j + 1)]
            if refine_views:
                parts.append(xv[0:3] / sr)
                parts.append(xv[3:6] / st)
            if refine_intrinsics:
                parts.append(xv[-3:-1] / sigma_principal_px)
                parts.append(xv[-1:] / sigma_focal_rel)
        return np.concatenate(parts)

    x0 = np.zeros(n_params)
    init_err = reprojection_errors(views, T0, L, np.where(seen[..., None], obs, np.nan))
    method = "lm" if len(resid(x0)) >= n_params else "trf"
    sol = least_squares(resid, x0, method=method, xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200 * n_params)
    vs, T = unpack(sol.x)
    err = reprojection_errors(vs, T, L, np.where(seen[..., None], obs, np.nan))
    corr = []
    for j in range(nv):
        if refine_views:
            corr.append(
                (
                    math.degrees(float(np.linalg.norm(sol.x[n_view * j : n_view * j + 3]))),
                    float(np.linalg.norm(sol.x[n_view * j + 3 : n_view * j + 6])),
                )
            )
        else:
            corr.append((0.0, 0.0))

    def rms(e: FloatArray) -> float:
        v = e[np.isfinite(e)]
        return float(np.sqrt(np.mean(v**2))) if v.size else math.nan

    return RefineResult(
        views=tuple(vs),
        T_patient_layout=T,
        reprojection_px=err,
        initial_reprojection_px=init_err,
        rms_px=rms(err),
        initial_rms_px=rms(init_err),
        view_corrections=tuple(corr),
        n_evaluations=int(sol.nfev),
        success=bool(sol.success),
        message=str(sol.message),
    )
