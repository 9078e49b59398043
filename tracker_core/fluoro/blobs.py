"""Laplacian-of-Gaussian blob detection of metal spheres in C-arm images, with sub-pixel centres.

The detector works on the attenuation image ``−log(I / I_ref)`` (a line-integral image, where a
sphere of radius r and attenuation μ has the chord profile ``2μ√(r² − ρ²)``). Scale-normalised LoG
``−σ² ∇²(G_σ * p)`` is evaluated on a scale grid around the size the magnification predicts; local
maxima in (u, v, σ) that are interior in scale, isotropic (Hessian eigenvalue ratio, rejects edges),
contrasted enough and of the expected size are kept. For the chord profile the best scale is
``σ = r / 1.66`` and the peak response is ``0.64 ×`` the centre contrast (measured numerically). The
centre is refined at full resolution by the background-subtracted intensity centroid (plane fit on a
ring), iterated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy import ndimage

from tracker_core.geometry import FloatArray

from .carm import CArmProjection

#: radius / σ at the LoG optimum for a projected sphere (chord profile); √2 would be a flat disc.
RADIUS_PER_SIGMA = 1.66
#: scale-normalised LoG peak / centre contrast for the chord profile at the optimal scale.
RESPONSE_PER_CONTRAST = 0.64


@dataclass(frozen=True)
class Blob:
    """A detected blob in pixel coordinates (u = column, v = row; centre of first pixel = 0)."""

    u: float
    v: float
    radius_px: float
    """Radius estimated from the LoG scale (RADIUS_PER_SIGMA · σ)."""
    response: float
    """Scale-normalised LoG response (line-integral units)."""
    contrast: float
    """Centre line integral above the local background (dimensionless, μ·chord)."""

    @property
    def uv(self) -> FloatArray:
        return np.array([self.u, self.v])


def attenuation_image(intensity: ArrayLike, reference: float | None = None) -> FloatArray:
    """``−log(I / I_ref)`` of a MONOCHROME2 intensity image; ``I_ref`` defaults to the 99.9th percentile."""
    img = np.asarray(intensity, dtype=np.float64)
    if img.ndim != 2:
        raise ValueError(f"expected a 2D image, got shape {img.shape}")
    ref = float(np.percentile(img, 99.9)) if reference is None else float(reference)
    if not ref > 0:
        raise ValueError("image has no positive intensity to take as the unattenuated reference")
    return np.asarray(-np.log(np.clip(img, 1e-3, None) / ref), dtype=np.float64)


def expected_radius_px(view: CArmProjection, diameter_mm: float, magnification: float | None = None) -> float:
    """Projected radius (pixels) of a sphere of ``diameter_mm`` at ``magnification`` (default SID/SOD)."""
    m = view.sid_mm / view.sod_mm if magnification is None else magnification
    return 0.5 * diameter_mm * m / min(view.pixel_spacing_mm)


def detect_blobs(
    attenuation: ArrayLike,
    radius_px: float,
    *,
    radius_tol: float = 0.35,
    min_contrast: float = 0.8,
    roi: tuple[int, int, int, int] | None = None,
    downsample: int | None = None,
    num_scales: int = 9,
    min_isotropy: float = 0.5,
    max_blobs: int = 40,
    fit_model: bool = True,
) -> list[Blob]:
    """LoG blobs of radius ``radius_px·(1 ± radius_tol)`` in an attenuation image (bright blobs).

    ``roi`` = (u0, v0, u1, v1), half-open, limits the search. ``downsample`` (default: so that the radius
    is ≥ 6 px) bins the image for the scale search; centres are refined at full resolution.
    ``min_contrast`` is in line-integral units (a 5 mm steel ball gives ~2–4).
    ``fit_model`` cross-checks each centroid with a robust fit of the projected-sphere profile
    (:func:`fit_sphere_profile`) and takes the fit where they disagree (another object overlapping the rim).
    Returns blobs sorted by response, strongest first.
    """
    img = np.asarray(attenuation, dtype=np.float64)
    if img.ndim != 2:
        raise ValueError(f"expected a 2D image, got shape {img.shape}")
    if not (radius_px > 0.5 and math.isfinite(radius_px)):
        raise ValueError(f"radius_px must be > 0.5 pixel, got {radius_px}")
    H, W = img.shape
    u0, v0, u1, v1 = (0, 0, W, H) if roi is None else roi
    u0, v0, u1, v1 = max(0, int(u0)), max(0, int(v0)), min(W, int(u1)), min(H, int(v1))
    if u1 - u0 < 4 or v1 - v0 < 4:
        raise ValueError(f"roi {roi} is empty or outside the {W}x{H} image")
    f = downsample if downsample is not None else max(1, int(radius_px // 6))
    sub = img[v0:v1, u0:u1]
    hh, ww = (sub.shape[0] // f) * f, (sub.shape[1] // f) * f
    small = sub[:hh, :ww].reshape(hh // f, f, ww // f, f).mean(axis=(1, 3)) if f > 1 else sub
    r_small = radius_px / f
    sigma0 = r_small / RADIUS_PER_SIGMA
    lo, hi = (1.0 - 1.5 * radius_tol), (1.0 + 1.5 * radius_tol)
    sigmas = sigma0 * np.exp(np.linspace(math.log(max(lo, 0.2)), math.log(hi), num_scales))
    stack = np.stack([-(s * s) * ndimage.gaussian_laplace(small, s) for s in sigmas])
    peaks = stack == ndimage.maximum_filter(stack, size=3, mode="nearest")
    floor = RESPONSE_PER_CONTRAST * min_contrast * 0.5
    peaks &= stack > floor
    peaks[0] = False
    peaks[-1] = False  # interior in scale: a size the magnification allows
    ks, ys, xs = np.nonzero(peaks)
    order = np.argsort(-stack[ks, ys, xs])[: max_blobs * 4]
    blobs: list[Blob] = []
    for idx in order:
        k, y, x = int(ks[idx]), int(ys[idx]), int(xs[idx])
        # parabolic refinement of log σ
        a, b, c = stack[k - 1, y, x], stack[k, y, x], stack[k + 1, y, x]
        den = a - 2 * b + c
        dk = 0.5 * (a - c) / den if den < 0 else 0.0
        ls = np.log(sigmas)
        sig = float(np.exp(ls[k] + dk * (ls[1] - ls[0])))
        radius = RADIUS_PER_SIGMA * sig * f
        if abs(radius / radius_px - 1.0) > radius_tol:
            continue
        if _isotropy(small, sigmas[k], y, x) < min_isotropy:
            continue
        uc, vc = u0 + (x + 0.5) * f - 0.5, v0 + (y + 0.5) * f - 0.5
        refined = refine_center(img, (uc, vc), radius_px)
        if refined is not None and fit_model:
            # the centroid is the most precise estimate on a clean background; where the robust profile fit
            # disagrees by more than the fit's own noise, something overlaps the rim: trust the fit
            fitted = fit_sphere_profile(img, refined[0], radius_px)
            if fitted is not None and math.dist(fitted[0], refined[0]) > max(0.1, 0.01 * radius_px):
                refined = fitted
        if refined is None:
            continue
        (ur, vr), contrast = refined
        if contrast < min_contrast:
            continue
        if any((bl.u - ur) ** 2 + (bl.v - vr) ** 2 < (0.8 * radius_px) ** 2 for bl in blobs):
            continue
        blobs.append(Blob(u=ur, v=vr, radius_px=radius, response=float(b), contrast=contrast))
        if len(blobs) >= max_blobs:
            break
    return blobs


def _isotropy(img: FloatArray, sigma: float, y: int, x: int) -> float:
    """|λ_min / λ_max| of the Hessian of the smoothed image at (y, x): 1 for a round blob, 0 for an edge."""
    r = math.ceil(4 * sigma) + 2
    y0, y1, x0, x1 = max(0, y - r), min(img.shape[0], y + r + 1), max(0, x - r), min(img.shape[1], x + r + 1)
    patch = img[y0:y1, x0:x1]
    cy, cx = y - y0, x - x0
    hyy = ndimage.gaussian_filter(patch, sigma, order=(2, 0))[cy, cx]
    hxx = ndimage.gaussian_filter(patch, sigma, order=(0, 2))[cy, cx]
    hxy = ndimage.gaussian_filter(patch, sigma, order=(1, 1))[cy, cx]
    ev = np.linalg.eigvalsh(np.array([[hyy, hxy], [hxy, hxx]]))
    big = float(np.max(np.abs(ev)))
    return float(np.min(np.abs(ev)) / big) if big > 0 else 0.0


def refine_center(
    img: FloatArray, uv: tuple[float, float], radius_px: float, iterations: int = 4
) -> tuple[tuple[float, float], float] | None:
    """Sub-pixel centre by the background-subtracted centroid; returns ((u, v), contrast) or None.

    The background is a plane fitted (with one outlier-rejection pass) on a ring 1.35–1.9 radii out,
    so a soft-tissue gradient does not pull the centroid.
    """
    H, W = img.shape
    uc, vc = float(uv[0]), float(uv[1])
    half = math.ceil(1.9 * radius_px) + 1
    contrast = 0.0
    for _ in range(iterations):
        iu, iv = round(uc), round(vc)
        ua, ub, va, vb = max(0, iu - half), min(W, iu + half + 1), max(0, iv - half), min(H, iv + half + 1)
        if ub - ua < 5 or vb - va < 5:
            return None
        patch = img[va:vb, ua:ub]
        vv, uu = np.mgrid[va:vb, ua:ub].astype(np.float64)
        rho = np.hypot(uu - uc, vv - vc)
        ring = (rho > 1.35 * radius_px) & (rho < 1.9 * radius_px)
        if ring.sum() < 12:
            return None
        A = np.column_stack([np.ones(ring.sum()), uu[ring] - uc, vv[ring] - vc])
        z = patch[ring]
        coef, *_ = np.linalg.lstsq(A, z, rcond=None)
        res = z - A @ coef
        mad = float(np.median(np.abs(res - np.median(res)))) + 1e-12
        keep = np.abs(res) < 3.0 * 1.4826 * mad + 1e-9
        if keep.sum() >= 12:
            coef, *_ = np.linalg.lstsq(A[keep], z[keep], rcond=None)
        bg = coef[0] + coef[1] * (uu - uc) + coef[2] * (vv - vc)
        inside = rho < 1.15 * radius_px
        w = np.clip(patch - bg, 0.0, None) * inside
        tot = float(w.sum())
        if tot <= 0:
            return None
        un, vn = float((w * uu).sum() / tot), float((w * vv).sum() / tot)
        core = rho < max(1.0, 0.25 * radius_px)
        contrast = float(np.mean((patch - bg)[core])) if core.any() else 0.0
        if math.hypot(un - uc, vn - vc) > radius_px:
            return None
        done = math.hypot(un - uc, vn - vc) < 1e-3
        uc, vc = un, vn
        if done:
            break
    return (uc, vc), contrast


def snap_to_blob(
    attenuation: ArrayLike, uv: ArrayLike, radius_px: float, max_shift_px: float | None = None
) -> FloatArray | None:
    """Move an operator's click onto the centre of the blob under it (sub-pixel), or None if there is none.

    ``max_shift_px`` (default the radius) bounds how far the centre may be from the click.
    """
    img = np.asarray(attenuation, dtype=np.float64)
    p = np.asarray(uv, dtype=np.float64).reshape(2)
    got = refine_center(img, (float(p[0]), float(p[1])), radius_px, iterations=8)
    if got is None:
        return None
    (u, v), contrast = got
    lim = radius_px if max_shift_px is None else max_shift_px
    if contrast <= 0 or math.hypot(u - p[0], v - p[1]) > lim:
        return None
    return np.array([u, v])


def fit_sphere_profile(img: FloatArray, uv: tuple[float, float], radius_px: float
                       ) -> tuple[tuple[float, float], float] | None:
    """Sub-pixel centre by fitting ``A·√(R² − ρ²) + plane`` (a projected sphere's chord profile) robustly.

    Pixels that the model cannot explain (another blob overlapping the rim, an edge) are down-weighted
    by soft-L1 weights in an iteratively reweighted, damped Gauss-Newton fit with the analytic Jacobian.
    Returns ((u, v), contrast), or None when the fit fails or wanders more than half a radius away.
    """
    H, W = img.shape
    u0, v0 = float(uv[0]), float(uv[1])
    half = math.ceil(1.7 * radius_px) + 1
    iu, iv = round(u0), round(v0)
    ua, ub, va, vb = max(0, iu - half), min(W, iu + half + 1), max(0, iv - half), min(H, iv + half + 1)
    if ub - ua < 7 or vb - va < 7:
        return None
    patch = img[va:vb, ua:ub].ravel()
    vv, uu = np.mgrid[va:vb, ua:ub]
    uu_f, vv_f = uu.ravel().astype(np.float64), vv.ravel().astype(np.float64)
    ring = np.hypot(uu_f - u0, vv_f - v0) > 1.3 * radius_px
    b0 = float(np.median(patch[ring])) if ring.any() else float(np.min(patch))
    peak = float(np.max(patch)) - b0
    x0 = np.array([u0, v0, radius_px, max(peak, 1e-3) / max(radius_px, 1e-3), b0, 0.0, 0.0])

    def model_and_jac(x: FloatArray) -> tuple[FloatArray, FloatArray]:
        du, dv = uu_f - x[0], vv_f - x[1]
        c = np.sqrt(np.clip(x[2] * x[2] - du * du - dv * dv, 0.0, None))
        f = x[3] * c + x[4] + x[5] * du + x[6] * dv
        inside = c > 0
        cs = np.where(inside, np.maximum(c, 0.5), 1.0)
        J = np.empty((patch.size, 7))
        J[:, 0] = np.where(inside, x[3] * du / cs, 0.0) - x[5]
        J[:, 1] = np.where(inside, x[3] * dv / cs, 0.0) - x[6]
        J[:, 2] = np.where(inside, x[3] * x[2] / cs, 0.0)
        J[:, 3] = c
        J[:, 4] = 1.0
        J[:, 5] = du
        J[:, 6] = dv
        return np.asarray(f, dtype=np.float64), J

    noise = float(np.median(np.abs(np.diff(patch[ring])))) if ring.sum() > 2 else 0.05
    s_robust = 3.0 * max(noise, 1e-3)
    # iteratively reweighted Gauss-Newton with Levenberg damping (soft-L1 weights), 7×7 normal equations
    x = x0.copy()
    lam = 1e-3
    f, J = model_and_jac(x)
    r = f - patch
    w = 1.0 / np.sqrt(1.0 + (r / s_robust) ** 2)
    cost = float(np.sum(w * r * r))
    ok = False
    for _ in range(40):
        JW = J * w[:, None]
        Hm = JW.T @ J
        g = JW.T @ r
        try:
            step = np.linalg.solve(Hm + lam * np.diag(np.diag(Hm) + 1e-12), -g)
        except np.linalg.LinAlgError:
            return None
        xn = x + step
        if not (0.2 * radius_px < xn[2] < 2.0 * radius_px):
            lam *= 10.0
            continue
        fn, Jn = model_and_jac(xn)
        rn = fn - patch
        wn = 1.0 / np.sqrt(1.0 + (rn / s_robust) ** 2)
        cn = float(np.sum(wn * rn * rn))
        if cn < cost:
            x, J, r, w, cost = xn, Jn, rn, wn, cn
            lam = max(lam / 3.0, 1e-7)
            if float(np.max(np.abs(step[:2]))) < 1e-4:
                ok = True
                break
        else:
            lam *= 5.0
            if lam > 1e6:
                ok = True
                break
    wandered = math.hypot(x[0] - u0, x[1] - v0) > 0.5 * radius_px
    if not ok or wandered or not (0.5 * radius_px < x[2] < 1.5 * radius_px):
        return None
    return (float(x[0]), float(x[1])), float(x[3] * x[2])
