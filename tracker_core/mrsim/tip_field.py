"""Needle-tip field from the Fourier dipole convolution, as a correction to the closed form.

The closed form (:mod:`tracker_core.mrsim.needle`) treats the rod as a line of dipoles with charged flat
end faces: exact along the shaft, approximate within a few radii of the tip, and blind to the tip's shape.
Here the tip region of a needle of given radius and tip shape is voxelised (0.2 mm) in the needle's own
frame, its six basis fields ``F_ij = IFFT[χ(k)(δ_ij/3 − k_i k_j/|k|²)]`` are computed once (Jenkinson et al.
2004: any B0 direction is then ``Σ b_i b_j F_ij``), and the closed form's own basis is subtracted. The
simulator adds ``Σ b_i b_j C_ij`` (``C = F − closed form``) near the tip, tapered to zero at the box edge and
along the shaft, where the closed form is exact.

Local frame: ``z`` = needle direction (hub → tip), tip point at the origin, ``x`` = the patient axis least
aligned with the needle made perpendicular to it (a bevel's face looks toward +x; its point is on −x).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .dipole import TipShape, needle_mask

#: Voxel of the tip grid (mm) and half-size of the box around the tip (mm, at least 4 radii).
TIP_VOXEL_MM = 0.2
TIP_BOX_MIN_MM = 6.0


@dataclass(frozen=True, eq=False)
class TipBasis:
    """Correction basis on a grid ``[k, j, i]`` in the needle's local frame (see the module docstring)."""

    origin_local: np.ndarray
    """Local coordinates (mm) of voxel (0, 0, 0)."""
    voxel_mm: float
    half_mm: float
    radius_mm: float
    corr: np.ndarray
    """(6, nk, nj, ni) float32: C_xx, C_yy, C_zz, C_xy, C_xz, C_yz of ΔBz/B0."""
    occupancy: np.ndarray
    """(nk, nj, ni) float32 metal fraction (for the inside test of shaped tips)."""


def local_frame(direction: np.ndarray) -> np.ndarray:
    """3×3 whose rows are the local x, y, z axes (patient coordinates) for a needle along ``direction``."""
    d = np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    e = np.zeros(3)
    e[int(np.argmin(np.abs(d)))] = 1.0
    x = e - (e @ d) * d
    x /= np.linalg.norm(x)
    y = np.cross(d, x)
    return np.stack([x, y, d])


_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


@functools.lru_cache(maxsize=12)
def tip_basis(radius_mm: float, tip: TipShape, tip_angle_deg: float, delta_chi: float) -> TipBasis:
    """The correction basis for one needle geometry (computed once per process: ~1–3 s)."""
    from .needle import shaft_and_tip_field

    v = TIP_VOXEL_MM
    H = max(TIP_BOX_MIN_MM, 4.0 * radius_mm)
    n_xy = round(2 * H / v) + 1
    n_z = round(3 * H / v) + 1
    tip_idx = np.array([H / v, H / v, 2 * H / v])
    occ = needle_mask((n_z, n_xy, n_xy), v, radius_mm, tip_index_ijk=tip_idx, axis_ijk=(0.0, 0.0, 1.0), tip=tip,
                      tip_angle_deg=tip_angle_deg)
    shape = (2 * n_z, 2 * n_xy, 2 * n_xy)
    spec = np.fft.rfftn(occ * np.float32(delta_chi), s=shape, axes=(0, 1, 2))
    kz = np.fft.fftfreq(shape[0], d=v).astype(np.float32)[:, None, None]
    ky = np.fft.fftfreq(shape[1], d=v).astype(np.float32)[None, :, None]
    kx = np.fft.rfftfreq(shape[2], d=v).astype(np.float32)[None, None, :]
    k2 = kx * kx + ky * ky + kz * kz
    k2[0, 0, 0] = 1.0
    ks = (kx, ky, kz)
    origin = -tip_idx * v
    # closed-form basis of the same finite rod (hub at the box's far edge)
    zz, yy, xx = np.meshgrid(origin[2] + v * np.arange(n_z), origin[1] + v * np.arange(n_xy),
                             origin[0] + v * np.arange(n_xy), indexing="ij")
    pts = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], 1)
    length = 2 * H + 0.5 * v
    cf_unit = {}
    eye = np.eye(3)
    for i in range(3):
        cf_unit[(i, i)] = np.asarray(shaft_and_tip_field(pts, np.zeros(3), eye[2], length, radius_mm, eye[i],
                                                         delta_chi)).reshape(occ.shape)
    corr = np.empty((6, *occ.shape), dtype=np.float32)
    for n, (i, j) in enumerate(_PAIRS):
        kern = (np.float32(1.0 / 3.0) if i == j else np.float32(0.0)) - ks[i] * ks[j] / k2
        kern[0, 0, 0] = 0.0
        F = np.fft.irfftn(spec * kern, s=shape, axes=(0, 1, 2))[:n_z, :n_xy, :n_xy]
        if i == j:
            M = cf_unit[(i, i)]
        else:
            bij = (eye[i] + eye[j]) / math.sqrt(2.0)
            cf_ij = np.asarray(shaft_and_tip_field(pts, np.zeros(3), eye[2], length, radius_mm, bij,
                                                   delta_chi)).reshape(occ.shape)
            M = cf_ij - 0.5 * (cf_unit[(i, i)] + cf_unit[(j, j)])
        corr[n] = F - M
    # inside the metal the correction is meaningless (no protons); keep it finite
    corr[:, occ > 0.5] = 0.0
    corr.setflags(write=False)
    occ.setflags(write=False)
    return TipBasis(origin_local=origin, voxel_mm=v, half_mm=H, radius_mm=radius_mm, corr=corr, occupancy=occ)


@functools.lru_cache(maxsize=32)
def _combined(basis: TipBasis, b: tuple[float, float, float]) -> np.ndarray:
    """``Σ b_i b_j C_ij`` for one B0 direction in the local frame (cached: a needle keeps its pose)."""
    weights = [b[i] * b[j] * (1.0 if i == j else 2.0) for i, j in _PAIRS]
    out = np.tensordot(np.asarray(weights, dtype=np.float32), basis.corr, axes=1).astype(np.float32)
    out.setflags(write=False)
    return out


def tip_correction(basis: TipBasis, p_local: np.ndarray, b_local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ΔBz/B0 correction, inside-metal flag) at local points (N, 3) for the local B0 direction.

    Zero outside the box; tapered over the outer quarter of the box and along the shaft beyond 3 radii
    behind the tip (where the closed form is exact and the grid is not).
    """
    from .phantom import _trilinear

    b = np.asarray(b_local, dtype=np.float64).reshape(3)
    C = _combined(basis, (round(float(b[0]), 9), round(float(b[1]), 9), round(float(b[2]), 9)))
    idx = (p_local - basis.origin_local) / basis.voxel_mm
    H = basis.half_mm
    r = np.sqrt(np.einsum("ij,ij->i", p_local, p_local))
    a = basis.radius_mm
    w = np.clip((H - r) / (0.25 * H), 0.0, 1.0) * np.clip((p_local[:, 2] + 3.0 * a) / a, 0.0, 1.0)
    val = _trilinear(C, idx) * w
    occ = _trilinear(basis.occupancy, idx)
    inside = (occ > 0.5) & (r < H)
    return np.asarray(val, dtype=np.float32), np.asarray(inside)
