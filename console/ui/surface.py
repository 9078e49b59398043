"""Iso-surfaces for the 3D scene: naive surface nets on a (downsampled) volume, and a lesion grown from
the picked target. scikit-image is not a dependency, so the extraction is implemented here (vectorised
numpy); the meshes are for display (translucent), not for measurement.

Vertices come back in patient LPS mm (through the volume's ``T_patient_voxel``), faces as triangle indices.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from tracker_core.geometry import FloatArray, transform_points
from tracker_core.volume import Volume


@dataclass(frozen=True, eq=False)
class Mesh:
    vertices: FloatArray
    """(N, 3) patient LPS mm."""
    faces: np.ndarray
    """(M, 3) int32 vertex indices."""

    @property
    def empty(self) -> bool:
        return len(self.faces) == 0


_CORNERS = np.array([[dk, dj, di] for dk in (0, 1) for dj in (0, 1) for di in (0, 1)])
# The 12 cube edges as pairs of corner indices (corner index = dk*4 + dj*2 + di).
_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8)
                   if int(np.abs(_CORNERS[a] - _CORNERS[b]).sum()) == 1])


def surface_nets(field: np.ndarray, level: float) -> tuple[FloatArray, np.ndarray]:
    """Naive surface nets of ``field[k, j, i]`` at ``level``.

    Returns vertices as ``(i, j, k)`` voxel coordinates and triangles. One vertex per cell that the
    surface crosses, at the mean of its edge crossings; one quad (two triangles) per grid edge with a
    sign change, joining the four cells around it.
    """
    f = np.asarray(field, dtype=np.float32)
    if f.ndim != 3 or min(f.shape) < 2:
        raise ValueError(f"surface_nets: need a 3D field of at least 2 voxels per axis, got shape {f.shape}")
    inside = f > level
    nk, nj, ni = f.shape
    # corner values of every cell: (8, nk-1, nj-1, ni-1)
    cv = np.stack([f[dk:nk - 1 + dk, dj:nj - 1 + dj, di:ni - 1 + di] for dk, dj, di in _CORNERS])
    cin = cv > level
    n_in = cin.sum(axis=0)
    active = (n_in > 0) & (n_in < 8)
    ks, js, is_ = np.nonzero(active)
    if len(ks) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int32)
    vals = cv[:, ks, js, is_]  # (8, A)
    acc = np.zeros((len(ks), 3))
    cnt = np.zeros(len(ks))
    for a, b in _EDGES:
        va, vb = vals[a], vals[b]
        cross = (va > level) != (vb > level)
        t = np.where(cross, (level - va) / np.where(va == vb, 1.0, vb - va), 0.0)
        pa, pb = _CORNERS[a].astype(float), _CORNERS[b].astype(float)
        p = pa[None, :] + t[:, None] * (pb - pa)[None, :]
        acc += np.where(cross[:, None], p, 0.0)
        cnt += cross
    local = acc / np.maximum(cnt, 1)[:, None]  # (dk, dj, di) within the cell
    vert_kji = np.stack([ks, js, is_], axis=1) + local
    index = -np.ones(active.shape, dtype=np.int64)
    index[ks, js, is_] = np.arange(len(ks))

    faces: list[np.ndarray] = []
    # For a grid edge along axis `ax` from point P to P+e_ax, the four cells around it are offset by
    # 0/-1 along the two other axes. Only interior edges (all four cells exist) make quads.
    for ax in range(3):
        o1, o2 = [x for x in range(3) if x != ax]
        sl_a = [slice(None)] * 3
        sl_b = [slice(None)] * 3
        sl_a[ax] = slice(0, f.shape[ax] - 1)
        sl_b[ax] = slice(1, f.shape[ax])
        change = inside[tuple(sl_a)] != inside[tuple(sl_b)]
        sign = inside[tuple(sl_a)]  # True: inside → outside along +ax
        # restrict to interior along o1, o2 (need index-1 and index, i.e. 1..n-2 as point coordinates)
        lim = [slice(None)] * 3
        lim[o1] = slice(1, f.shape[o1] - 1)
        lim[o2] = slice(1, f.shape[o2] - 1)
        ch = np.zeros_like(change)
        ch[tuple(lim)] = change[tuple(lim)]
        pts = np.argwhere(ch)
        if len(pts) == 0:
            continue
        s = sign[tuple(pts.T)]

        def cell(d1: int, d2: int, pts: np.ndarray = pts, o1: int = o1, o2: int = o2) -> np.ndarray:
            q = pts.copy()
            q[:, o1] -= d1
            q[:, o2] -= d2
            return index[q[:, 0], q[:, 1], q[:, 2]]

        c00, c10, c11, c01 = cell(1, 1), cell(0, 1), cell(0, 0), cell(1, 0)
        ok = (c00 >= 0) & (c10 >= 0) & (c11 >= 0) & (c01 >= 0)
        c00, c10, c11, c01, s = c00[ok], c10[ok], c11[ok], c01[ok], s[ok]
        # Outward winding. (c00, c10, c11) has normal e_o1 × e_o2 in (k, j, i) order, i.e. +ax for ax 0 and 2
        # and −ax for ax 1; the vertices are returned in (i, j, k) order, which mirrors it once more.
        # Outward is +ax where the inside is at P (s True).
        t1 = np.stack([c00, c10, c11], axis=1)
        t2 = np.stack([c00, c11, c01], axis=1)
        flip = s if ax in (0, 2) else ~s
        t1[flip] = t1[flip][:, ::-1]
        t2[flip] = t2[flip][:, ::-1]
        faces += [t1, t2]
    tri = np.concatenate(faces).astype(np.int32) if faces else np.zeros((0, 3), dtype=np.int32)
    return vert_kji[:, ::-1].copy(), tri


def _to_patient(volume: Volume, verts_ijk: FloatArray, step: int, offset_ijk: np.ndarray) -> FloatArray:
    return transform_points(volume.T_patient_voxel, verts_ijk * step + offset_ijk)


def body_surface(volume: Volume, *, step: int = 3, level: float | None = None) -> Mesh:
    """The skin surface (tissue vs air) of the volume, downsampled by ``step`` voxels per axis.

    ``level`` defaults to halfway between the background (5th percentile) and the tissue median.
    """
    a = np.asarray(volume.array, dtype=np.float32)
    small = ndimage.uniform_filter(a, size=step)[::step, ::step, ::step]
    if level is None:
        bg = float(np.percentile(small, 5))
        tissue = float(np.median(small[small > bg + 0.1 * (float(small.max()) - bg)])) if small.max() > bg else bg
        level = bg + 0.5 * (tissue - bg)
    # pad with background so the surface closes at the field-of-view edge
    pad = np.pad(small, 1, mode="constant", constant_values=float(small.min()))
    v, f = surface_nets(pad, level)
    return Mesh(_to_patient(volume, v - 1.0, step, np.zeros(3)), f)


def lesion_surface(volume: Volume, seed_patient: np.ndarray, *, radius_mm: float = 25.0,
                   tolerances: tuple[float, ...] = (0.25, 0.18, 0.12, 0.08)) -> Mesh:
    """The lesion around the picked target, for display: the region connected to the seed whose smoothed
    intensity is within ``tolerance`` × the local intensity range of the seed's, inside a ball of
    ``radius_mm``; the widest tolerance whose region stays clear of the ball's edge (a distinct lesion, not
    the tissue it sits in). Empty if the seed is outside the volume or no tolerance gives a closed region."""
    empty = Mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int32))
    inv = np.linalg.inv(volume.T_patient_voxel)
    seed = transform_points(inv, np.asarray(seed_patient, dtype=np.float64))
    sp = volume.spacing
    si = np.round(seed).astype(int)
    if np.any(si < 0) or np.any(si >= np.array(volume.shape_ijk)):
        return empty
    r = np.ceil(radius_mm / sp).astype(int)
    lo = np.maximum(si - r, 0)
    hi = np.minimum(si + r + 1, np.array(volume.shape_ijk))
    if np.any(hi - lo < 3):
        return empty
    roi = np.asarray(volume.array[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]], dtype=np.float32)
    roi = ndimage.gaussian_filter(roi, 1.0)
    s = si - lo
    v0 = float(roi[s[2], s[1], s[0]])
    rng = float(np.percentile(roi, 98) - np.percentile(roi, 2)) or 1.0
    kk, jj, ii = np.meshgrid(*(np.arange(n) for n in roi.shape), indexing="ij")
    d2 = ((ii - s[0]) * sp[0]) ** 2 + ((jj - s[1]) * sp[1]) ** 2 + ((kk - s[2]) * sp[2]) ** 2
    ball = d2 <= radius_mm ** 2
    rim = ball & (d2 > (radius_mm - 2.0 * float(sp.max())) ** 2)
    region = None
    for tol in tolerances:
        # opening cuts the one-voxel bridges that partial-volume voxels on tissue interfaces form
        band = ndimage.binary_opening((np.abs(roi - v0) <= tol * rng) & ball)
        lab, _ = ndimage.label(band)
        if lab[s[2], s[1], s[0]] == 0:
            continue
        cand = lab == lab[s[2], s[1], s[0]]
        if cand.sum() >= 8 and not np.any(cand & rim):
            region = cand
            break
    if region is None:
        return empty
    field = ndimage.gaussian_filter(np.pad(region.astype(np.float32), 1), 0.8)
    v, f = surface_nets(field, 0.5)
    return Mesh(_to_patient(volume, v - 1.0, 1, lo.astype(float)), f)
