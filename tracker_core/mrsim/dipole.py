"""Fourier dipole convolution: the field of any susceptibility distribution (Salomir 2003, Marques & Bowtell 2005).

``ΔBz(k) = B0 · Δχ(k) · (1/3 − (k·b̂)²/|k|²)`` with the k = 0 term set to 0 (demodulated, relative to the
background), on a zero-padded grid. Used to check the closed-form needle field and to get the field of
tips that are not flat (bevel, trocar), see :func:`needle_mask`.

Grids are indexed ``[k, j, i]`` like every volume in the project; vectors (``b0_dir``, ``voxel_mm``) are
given in the grid's ``(i, j, k)`` axis order.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from .constants import DELTA_CHI_TITANIUM

TipShape = Literal["flat", "conical", "bevel"]


def _three(v: ArrayLike, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.size == 1:
        a = np.repeat(a, 3)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be one or three finite numbers, got {np.asarray(v).tolist()}")
    return a


def dipole_field(mask: ArrayLike, voxel_mm: ArrayLike, b0_dir: ArrayLike, *,
                 delta_chi: float = DELTA_CHI_TITANIUM, pad_factor: ArrayLike = 2.0) -> np.ndarray:
    """ΔBz/B0 (dimensionless) of ``delta_chi × mask`` on a grid ``[k, j, i]``.

    ``mask`` is a boolean or fractional occupancy in [0, 1] (a smooth edge reduces Gibbs ringing);
    ``voxel_mm`` the spacing along (i, j, k); ``b0_dir`` the B0 direction in (i, j, k); ``pad_factor`` the
    zero-padding per axis (≥ 1; 1 along an axis makes the object periodic there, which is how an infinite
    cylinder along that axis is modelled). Computed in float32 with real FFTs; returns float32 of
    ``mask``'s shape.
    """
    m = np.asarray(mask, dtype=np.float32)
    if m.ndim != 3:
        raise ValueError(f"dipole_field: mask must be 3D [k, j, i], got shape {m.shape}")
    sp = _three(voxel_mm, "voxel_mm")
    if np.any(sp <= 0):
        raise ValueError(f"dipole_field: voxel_mm must be > 0, got {sp.tolist()}")
    b = _three(b0_dir, "b0_dir")
    nb = float(np.linalg.norm(b))
    if nb < 1e-9:
        raise ValueError("dipole_field: b0_dir has zero length")
    b = b / nb
    pf = _three(pad_factor, "pad_factor")
    if np.any(pf < 1):
        raise ValueError(f"dipole_field: pad_factor must be >= 1, got {pf.tolist()}")
    nk, nj, ni = m.shape
    shape_kji = [math.ceil(n * f) for n, f in zip((nk, nj, ni), (pf[2], pf[1], pf[0]), strict=True)]
    # k-space coordinates (cycles/mm) along each grid axis; the last axis is the half spectrum (rfft).
    kk = np.fft.fftfreq(shape_kji[0], d=sp[2]).astype(np.float32)[:, None, None]
    kj = np.fft.fftfreq(shape_kji[1], d=sp[1]).astype(np.float32)[None, :, None]
    ki = np.fft.rfftfreq(shape_kji[2], d=sp[0]).astype(np.float32)[None, None, :]
    k2 = ki * ki + kj * kj + kk * kk
    kb = ki * np.float32(b[0]) + kj * np.float32(b[1]) + kk * np.float32(b[2])
    with np.errstate(divide="ignore", invalid="ignore"):
        kernel = np.float32(1.0 / 3.0) - kb * kb / k2
    kernel[0, 0, 0] = 0.0
    spec = np.fft.rfftn(m, s=shape_kji, axes=(0, 1, 2))
    spec *= kernel
    spec *= np.float32(delta_chi)
    out = np.fft.irfftn(spec, s=shape_kji, axes=(0, 1, 2))[:nk, :nj, :ni]
    return np.asarray(out, dtype=np.float32)


def needle_mask(shape_kji: tuple[int, int, int], voxel_mm: float, radius_mm: float, *,
                tip_index_ijk: ArrayLike, axis_ijk: ArrayLike = (0.0, 0.0, 1.0), tip: TipShape = "flat",
                tip_angle_deg: float = 30.0, edge_sharpness_per_mm: float = 20.0) -> np.ndarray:
    """Fractional occupancy of a needle on an isotropic grid ``[k, j, i]`` (a smooth Heaviside edge,
    ``1/(1 + exp(−2k·dist))`` with ``k = edge_sharpness_per_mm`` as in FORECAST's ``cylinderModel.m``).

    The shaft runs from the grid edge to the tip at ``tip_index_ijk`` (voxel index, may be fractional)
    along unit ``axis_ijk`` (hub → tip). ``tip``: ``"flat"`` (the closed form's end face), ``"conical"``
    (a symmetric point, trocar-like, half-angle ``tip_angle_deg``), or ``"bevel"`` (a single oblique face at
    ``tip_angle_deg`` to the axis, as on a Chiba needle).
    """
    if radius_mm <= 0 or voxel_mm <= 0:
        raise ValueError("needle_mask: radius_mm and voxel_mm must be > 0")
    nk, nj, ni = shape_kji
    ax = np.asarray(axis_ijk, dtype=np.float64).reshape(3)
    ax = ax / np.linalg.norm(ax)
    t0 = np.asarray(tip_index_ijk, dtype=np.float64).reshape(3) * voxel_mm
    k_idx, j_idx, i_idx = np.meshgrid(np.arange(nk), np.arange(nj), np.arange(ni), indexing="ij")
    rel = np.stack([i_idx, j_idx, k_idx], axis=-1).astype(np.float64) * voxel_mm - t0
    t = rel @ ax
    rho = rel - t[..., None] * ax
    r = np.sqrt(np.einsum("...i,...i->...", rho, rho))
    radial = radius_mm - r
    tan = math.tan(math.radians(tip_angle_deg))
    if tip == "flat":
        axial = -t
    elif tip == "conical":
        # cone of half-angle α whose apex is at the tip: inside where r < (−t)·tanα.
        axial = (-t) * tan - r
        axial = axial * math.cos(math.radians(tip_angle_deg))
    elif tip == "bevel":
        # oblique face through the tip: keep points behind the plane tilted by the bevel angle.
        perp = np.array([1.0, 0.0, 0.0]) if abs(ax[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        perp = perp - (perp @ ax) * ax
        perp /= np.linalg.norm(perp)
        # the face passes through the tip point on the shaft's edge (r = radius on the −perp side)
        n = ax * math.sin(math.radians(tip_angle_deg)) + perp * math.cos(math.radians(tip_angle_deg))
        axial = -((rel + radius_mm * perp) @ n)
    else:
        raise ValueError(f"needle_mask: tip must be 'flat', 'conical' or 'bevel', got {tip!r}")
    dist = np.minimum(radial, axial)
    with np.errstate(over="ignore"):
        occ = 1.0 / (1.0 + np.exp(-2.0 * edge_sharpness_per_mm * dist))
    return np.asarray(occ, dtype=np.float32)
