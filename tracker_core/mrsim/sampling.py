"""Sub-voxel sampling: where to supersample near the needle, and how finely.

The needle's field varies fastest across its axis (∝ 1/r³ gradient) and not at all along a straight
shaft, so the sub-sample count along each image axis ``e`` scales with ``|e × d|`` (``d`` the needle axis),
and the fine region's radius follows from requiring the bSSFP phase ``2π·Δf·TR`` to change by at most
``MAX_PHASE_STEP_RAD`` between neighbouring sub-samples.
"""

from __future__ import annotations

import math

import numpy as np

#: Largest phase change (rad) between adjacent samples that the sampling tries to keep outside the void.
MAX_PHASE_STEP_RAD = 0.5


def field_envelope_hz(r_mm: float, a_mm: float, df0_hz: float, sin2: float, cos_abs: float) -> float:
    """Upper bound of |Δf| at distance ``r`` from a rod of radius ``a`` (shaft and tip terms)."""
    return df0_hz * (a_mm / max(r_mm, a_mm)) ** 2 * max(sin2, 0.5 * cos_abs)


def fine_radius_mm(step_mm: float, a_mm: float, df0_hz: float, sin2: float, cos_abs: float,
                   t_ms: float) -> float:
    """Radius beyond which samples ``step_mm`` apart keep the phase step below ``MAX_PHASE_STEP_RAD``.

    With ``|∇Δf| ≈ 2·E(r)/r`` and ``E(r) = Δf0·s·a²/r²``: ``r³ = 4π·t·Δf0·s·a²·step / MAX_PHASE_STEP``.
    """
    s = max(sin2, 0.5 * cos_abs)
    r3 = 4.0 * math.pi * t_ms * 1e-3 * df0_hz * s * a_mm * a_mm * step_mm / MAX_PHASE_STEP_RAD
    return max(a_mm, r3 ** (1.0 / 3.0))


def counts_along(axes: np.ndarray, spacing_mm: np.ndarray, d: np.ndarray, step_mm: float,
                 isotropic: bool) -> list[int]:
    """Sub-samples per voxel along each axis (rows of ``axes``, unit vectors) for a needle along ``d``."""
    out = []
    for e, sp in zip(axes, spacing_mm, strict=True):
        frac = 1.0 if isotropic else math.sqrt(max(0.0, 1.0 - float(e @ d) ** 2))
        out.append(max(1, math.ceil(sp / step_mm * max(frac, 0.05))))
    return out


def strata(n: int) -> np.ndarray:
    """Centres of ``n`` equal strata of a unit interval centred on 0: ``(i + ½)/n − ½``."""
    return (np.arange(n, dtype=np.float64) + 0.5) / n - 0.5


def segment_slab_distance(pu: np.ndarray, pv: np.ndarray, A: np.ndarray, e: np.ndarray, L: float,
                          H: float) -> np.ndarray:
    """Distance from each pixel column ``{(pu, pv, w): |w| ≤ H}`` to the segment ``A + s·e``, s ∈ [0, L].

    Coordinates are slice-frame mm (u, v, w). For fixed s the best w is clamped, so the squared distance
    is the in-plane distance² plus the excess ``max(0, |A_w + s·e_w| − H)²``; on each of the three
    pieces of s (below, inside, above the slab) that is quadratic in s and minimised in closed form.
    """
    ew = float(e[2])
    eu, ev = float(e[0]), float(e[1])
    d0u = pu - A[0]
    d0v = pv - A[1]
    e2 = eu * eu + ev * ev
    pieces: list[tuple[float, float, float, float]] = []  # (s_lo, s_hi, alpha, beta): excess = alpha + beta s
    if abs(ew) < 1e-12:
        ex = max(0.0, abs(float(A[2])) - H)
        pieces.append((0.0, L, ex, 0.0))
    else:
        s_a = (-H - A[2]) / ew
        s_b = (H - A[2]) / ew
        s_in_lo, s_in_hi = min(s_a, s_b), max(s_a, s_b)
        bounds = [(0.0, min(L, s_in_lo)), (max(0.0, s_in_lo), min(L, s_in_hi)), (max(0.0, s_in_hi), L)]
        for k, (lo, hi) in enumerate(bounds):
            if hi < lo:
                continue
            if k == 1:
                pieces.append((lo, hi, 0.0, 0.0))
            else:
                mid = 0.5 * (lo + hi)
                sign = 1.0 if (A[2] + mid * ew) > 0 else -1.0
                pieces.append((lo, hi, sign * float(A[2]) - H, sign * ew))
    best = np.full(pu.shape, np.inf)
    for lo, hi, al, be in pieces:
        denom = e2 + be * be
        if denom > 1e-15:
            s_opt = np.clip((d0u * eu + d0v * ev - al * be) / denom, lo, hi)
        else:
            s_opt = np.full(pu.shape, lo)
        s = s_opt
        du = d0u - s * eu
        dv = d0v - s * ev
        ex = np.maximum(0.0, al + be * s)
        np.minimum(best, du * du + dv * dv + ex * ex, out=best)
    return np.asarray(np.sqrt(best))
