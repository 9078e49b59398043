"""Fit a line to a needle mask in a slice and find the artifact's two ends, in patient mm.

The mask's pixel centres are mapped to patient LPS mm with the slice's ``T_patient_pixel``; PCA
(:func:`tracker_core.geometry.pca`) gives a first axis, refined by a centre-line fit (one centre per
along-axis bin, so a wide blob at one end does not tilt the axis); the ends are found by a run-length walk
along the axis inside a narrow band around it, with sub-pixel ends from the band's occupancy integral
(docs/tracking.md, "Localisation").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tracker_core.geometry import FloatArray, check_affine, pca

from .needle_types import LocalizationError

#: Fewest mask pixels a line is fitted to.
MIN_PIXELS = 4

#: Half-width of the end-walk band as a fraction of the artifact's median width.
BAND_FRACTION = 0.5


@dataclass(frozen=True)
class MaskLine:
    """A line fitted to a mask, and the artifact's extent along it (patient LPS mm)."""

    centroid_patient: FloatArray
    """A point on the fitted centre line (near the mask's centroid)."""
    axis_patient: FloatArray
    """Unit direction of the line, in the slice plane; sign as oriented by the caller's hint."""
    t_start_mm: float
    """Start of the artifact along ``axis_patient`` from ``centroid_patient`` (mm, ≤ t_end)."""
    t_end_mm: float
    """End of the artifact along ``axis_patient`` (mm)."""
    explained_variance_ratio: float
    """λ1 / (λ1 + λ2) of the in-plane PCA of the mask points (1 for a line)."""
    eigenvalues_mm2: FloatArray
    """In-plane PCA variances (mm²), descending (two values)."""
    width_mm: float
    """Median extent of the mask across the axis (mm)."""
    n_pixels: int
    """Mask pixels fitted."""
    normal_patient: FloatArray
    """Unit normal of the slice plane (patient LPS)."""
    across_patient: FloatArray
    """Unit in-plane direction perpendicular to the axis: ``normal × axis``."""
    direction_sigma_rad: float = float("nan")
    """Standard error of the in-plane direction from the centre-line fit (radians, inflated ×2 for the
    artifact's correlated lopsidedness); NaN when too few bins were fitted."""

    @property
    def start_patient(self) -> FloatArray:
        out: FloatArray = self.centroid_patient + self.t_start_mm * self.axis_patient
        return out

    @property
    def end_patient(self) -> FloatArray:
        out: FloatArray = self.centroid_patient + self.t_end_mm * self.axis_patient
        return out

    @property
    def length_mm(self) -> float:
        return self.t_end_mm - self.t_start_mm


def check_mask(mask: ArrayLike, name: str = "mask") -> NDArray[np.bool_]:
    """A 2D bool array (any numeric/bool input is compared with 0) or a clear error."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise LocalizationError(f"{name}: expected a 2D (rows, columns) array, got shape {m.shape}")
    if m.dtype != np.bool_:
        if not np.issubdtype(m.dtype, np.number):
            raise LocalizationError(f"{name}: expected a bool or numeric array, got dtype {m.dtype}")
        m = m != 0
    return m


def mask_points_patient(mask: NDArray[np.bool_], T_patient_pixel: FloatArray) -> FloatArray:
    """Pixel centres of the mask, ``(N, 3)`` patient LPS mm (pixel ``(u, v)`` = ``mask[v, u]``)."""
    v, u = np.nonzero(mask)
    uv = np.stack([u, v], axis=1).astype(np.float64)
    out: FloatArray = uv @ T_patient_pixel[:3, :2].T + T_patient_pixel[:3, 3]
    return out


def _plane_frame(T: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, float, float]:
    """Unit normal, unit column/row directions and the spacings (column, row) of a slice affine."""
    c0, c1 = T[:3, 0], T[:3, 1]
    s0, s1 = float(np.linalg.norm(c0)), float(np.linalg.norm(c1))
    if s0 <= 0 or s1 <= 0:
        raise LocalizationError("T_patient_pixel: zero pixel spacing")
    n = np.cross(c0, c1)
    nn = float(np.linalg.norm(n))
    if nn < 1e-9 * s0 * s1:
        raise LocalizationError("T_patient_pixel: the pixel axes are parallel (degenerate slice)")
    return n / nn, c0 / s0, c1 / s1, s0, s1


def _sample_mask(mask: NDArray[np.bool_], T_pixel_inplane: FloatArray, P: FloatArray) -> NDArray[np.float64]:
    """Nearest-neighbour mask value at patient points ``P`` (``(..., 3)``); 0 outside the image."""
    uv = (P - T_pixel_inplane[:, 3]) @ T_pixel_inplane[:, :3].T
    u = np.rint(uv[..., 0]).astype(np.int64)
    v = np.rint(uv[..., 1]).astype(np.int64)
    rows, cols = mask.shape
    ok = (u >= 0) & (u < cols) & (v >= 0) & (v < rows)
    out = np.zeros(P.shape[:-1], dtype=np.float64)
    out[ok] = mask[v[ok], u[ok]]
    return out


def fit_mask_line(mask: ArrayLike, T_patient_pixel: ArrayLike, *, orient: ArrayLike | None = None,
                  max_gap_mm: float | None = None, refine_iterations: int = 2,
                  expected_ends: tuple[ArrayLike, ArrayLike] | None = None,
                  expected_margin_mm: float = 10.0) -> MaskLine:
    """Fit the needle's centre line to ``mask`` and find the artifact's extent along it.

    ``orient`` (a patient-frame direction) fixes the sign of the axis (``axis · orient ≥ 0``); without it
    the axis's largest-magnitude component is made positive. ``max_gap_mm`` is the largest hole in the
    artifact the end walk steps over (default 3 pixels): a ragged end with detached specks beyond such a
    gap does not extend the needle.

    ``expected_ends`` (two patient points, e.g. the predicted entry and tip) choose which pieces of a broken
    artifact belong to the needle: every run of the walk that overlaps the expected extent (± the margin)
    is kept and the ends are the outermost kept runs' ends. A needle nearly parallel to B0 has a faint,
    broken shaft artifact and a separate bloom at the tip; without this the largest piece alone would win.
    """
    m = check_mask(mask)
    T = check_affine(T_patient_pixel, "T_patient_pixel")
    n_pix = int(np.count_nonzero(m))
    if n_pix < MIN_PIXELS:
        raise LocalizationError(f"mask has {n_pix} pixels; at least {MIN_PIXELS} are needed to fit a needle")
    normal, _, _, s0, s1 = _plane_frame(T)
    px = min(s0, s1)
    P = mask_points_patient(m, T)
    first = pca(P)
    c, a = first.centroid, first.axis
    hint = np.asarray(orient, dtype=np.float64).reshape(3) if orient is not None else None
    dir_sigma = float("nan")

    for _ in range(max(0, refine_iterations)):
        X = P - c
        t = X @ a
        across = np.cross(normal, a)
        s = X @ across
        # One centre per along-axis bin of one pixel: the centre line, not the mass, sets the axis.
        bins = np.floor(np.round(t / px, 9) + 0.25).astype(np.int64)
        ub, inv = np.unique(bins, return_inverse=True)
        if ub.size < 2:
            break
        counts = np.bincount(inv).astype(np.float64)
        tb = np.bincount(inv, weights=t) / counts
        sb = np.bincount(inv, weights=s) / counts
        # Trim bins far off the line (specks, a side lobe): beyond 3 robust sigmas of the residual.
        for _trim in range(2):
            if tb.size < 2:
                break
            coef = np.polyfit(tb, sb, 1)
            res = sb - np.polyval(coef, tb)
            mad = float(np.median(np.abs(res - np.median(res)))) * 1.4826
            keep = np.abs(res) <= max(3.0 * mad, 0.5 * px)
            if keep.all() or keep.sum() < 2:
                break
            tb, sb = tb[keep], sb[keep]
        if tb.size < 2:
            break
        slope, icpt = np.polyfit(tb, sb, 1)
        if tb.size > 3:
            resid = sb - (slope * tb + icpt)
            sxx = float(np.sum((tb - tb.mean()) ** 2))
            sd = float(np.sqrt(np.sum(resid**2) / (tb.size - 2)))
            dir_sigma = 2.0 * max(sd, 0.25 * px) / np.sqrt(max(sxx, 1e-9))
        new_a = a + slope * across
        new_a /= np.linalg.norm(new_a)
        c = c + icpt * across
        a = new_a

    # Final frame and sign.
    if hint is not None:
        if float(a @ hint) < 0:
            a = -a
    else:
        k = int(np.argmax(np.abs(a)))
        if a[k] < 0:
            a = -a
    across = np.cross(normal, a)
    X = P - c
    t = X @ a
    s = X @ across
    c = c + float(np.mean(t)) * a  # keep the reference point near the mask's middle
    t = t - float(np.mean(t))
    ev_raw = np.linalg.eigvalsh(np.cov(np.stack([t, s]))) if t.size > 2 else np.array([0.0, float(np.var(t))])
    ev2: FloatArray = np.asarray(np.clip(np.sort(ev_raw)[::-1], 0.0, None), dtype=np.float64)
    evr = float(ev2[0] / ev2.sum()) if ev2.sum() > 0 else 0.0

    # Width: extent across the axis per along-axis bin (pixel-centre span + one pixel).
    bins = np.floor(np.round(t / px, 9) + 0.25).astype(np.int64)
    ub, inv = np.unique(bins, return_inverse=True)
    smin = np.full(ub.size, np.inf)
    smax = np.full(ub.size, -np.inf)
    np.minimum.at(smin, inv, s)
    np.maximum.at(smax, inv, s)
    width = float(np.median(smax - smin)) + px

    # Run-length walk in a band of half-width h around the line; occupancy o(t) in 0..1.
    h = max(0.5 * px, BAND_FRACTION * width)
    dt = 0.25 * px
    gap = 3.0 * px if max_gap_mm is None else float(max_gap_mm)
    t_lo, t_hi = float(t.min()) - 2.0 * px, float(t.max()) + 2.0 * px
    ts = np.arange(t_lo, t_hi + dt, dt)
    k_s = max(4, int(np.ceil(2 * h / (0.25 * px))))
    ss = ((np.arange(k_s) + 0.5) / k_s * 2.0 - 1.0) * h  # cell midpoints: never on a pixel boundary
    grid = c[None, None, :] + ts[:, None, None] * a[None, None, :] + ss[None, :, None] * across[None, None, :]
    occ = _sample_mask(m, T_pixel_inplane_from(T, normal), grid).mean(axis=1)
    # "On" relative to the band's typical occupancy inside the artifact (the band may be wider than it).
    pos = occ[occ > 0]
    o_ref = float(np.percentile(pos, 90)) if pos.size else 0.0
    on = occ >= 0.5 * o_ref if o_ref > 0 else np.zeros_like(occ, dtype=bool)
    if not on.any():
        # A mask too thin for the band (e.g. 1-px wide): fall back to the points' own extent.
        return MaskLine(c, a, float(t.min()) - 0.5 * px, float(t.max()) + 0.5 * px, evr, ev2, width, n_pix,
                        normal, across, dir_sigma)
    idx = np.flatnonzero(on)
    # Runs of "on" samples, merged over gaps up to `gap`.
    breaks = np.flatnonzero(np.diff(idx) * dt > gap + 1e-9)
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    ends = np.concatenate([idx[breaks], [idx[-1]]])
    mass = np.array([occ[s_:e_ + 1].sum() for s_, e_ in zip(starts, ends, strict=True)])
    r = int(np.argmax(mass))
    i0, i1 = int(starts[r]), int(ends[r])
    if expected_ends is not None:
        te = [float((np.asarray(p, dtype=np.float64).reshape(3) - c) @ a) for p in expected_ends]
        lo, hi = min(te) - expected_margin_mm, max(te) + expected_margin_mm
        kept = [(int(s_), int(e_)) for s_, e_, m_ in zip(starts, ends, mass, strict=True)
                if ts[e_] >= lo and ts[s_] <= hi and m_ * dt >= 0.5 * px]
        if kept:
            i0, i1 = min(k[0] for k in kept), max(k[1] for k in kept)
    # Sub-pixel ends: from a point two pixels inside, add the occupancy integral out to two pixels beyond.
    w_in = round(2.0 * px / dt)
    w_out = round(2.0 * px / dt)
    j_hi = i1 - w_in
    j_lo = i0 + w_in
    if i1 - i0 < 2 * w_in:
        # Short artifact (< 4 px): the plain run ends.
        t_start = float(ts[i0]) - 0.5 * dt
        t_end = float(ts[i1]) + 0.5 * dt
    else:
        hi_stop = min(i1 + w_out, ts.size - 1)
        lo_stop = max(i0 - w_out, 0)
        # The band's occupancy inside the run (< 1 where the band is wider than the artifact or holed).
        o_in = float(np.clip(np.median(occ[j_lo:j_hi + 1]), 0.25, 1.0)) if j_hi >= j_lo else o_ref
        t_end = float(ts[j_hi]) - 0.5 * dt + float(occ[j_hi:hi_stop + 1].sum()) * dt / o_in
        t_start = float(ts[j_lo]) + 0.5 * dt - float(occ[lo_stop:j_lo + 1].sum()) * dt / o_in
    return MaskLine(c, a, t_start, t_end, evr, ev2, width, n_pix, normal, across, dir_sigma)


def T_pixel_inplane_from(T_patient_pixel: FloatArray, normal: FloatArray) -> FloatArray:
    """3×4 ``[A⁻¹ | origin]`` used by :func:`_sample_mask`: ``uvw = A⁻¹ (p − origin)``."""
    A = np.column_stack([T_patient_pixel[:3, 0], T_patient_pixel[:3, 1], normal])
    out: FloatArray = np.column_stack([np.linalg.inv(A), T_patient_pixel[:3, 3]])
    return out
