"""Patches sampled from a slice on a grid laid out in patient mm: the learned refiners' inputs.

A slice's pixel ``(u, v)`` (column, row) lies at ``T_patient_pixel @ (u, v, 0, 1)``. A grid point
``origin + r·row_dir + c·col_dir`` (patient mm, in the slice's plane) is turned back into ``(u, v)`` by least
squares against the affine's two in-plane columns (exact for points in the plane) and each map is read there
bilinearly, with edge values beyond the image.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from tracker_core.geometry import check_affine


def sample_plane_grid(maps: tuple[NDArray[np.floating], ...], T_patient_pixel: ArrayLike, origin_patient: ArrayLike,
                      row_dir: ArrayLike, col_dir: ArrayLike, rows_mm: NDArray[np.float64],
                      cols_mm: NDArray[np.float64]) -> NDArray[np.float32]:
    """``(len(maps), len(rows_mm), len(cols_mm))`` float32: every map (all the slice's shape) sampled at
    ``origin + rows_mm[i]·row_dir + cols_mm[j]·col_dir``. A ``ValueError`` names maps that are not 2D arrays of
    one shape."""
    T = check_affine(T_patient_pixel, "T_patient_pixel")
    arrays = [np.asarray(m, dtype=np.float64) for m in maps]
    if not arrays or arrays[0].ndim != 2 or any(a.shape != arrays[0].shape for a in arrays):
        raise ValueError(f"maps must be 2D arrays of one shape, got {[a.shape for a in arrays]}")
    o = np.asarray(origin_patient, dtype=np.float64).reshape(3)
    r = np.asarray(row_dir, dtype=np.float64).reshape(3)
    c = np.asarray(col_dir, dtype=np.float64).reshape(3)
    rows = np.asarray(rows_mm, dtype=np.float64)
    cols = np.asarray(cols_mm, dtype=np.float64)
    pts = o[None, None, :] + rows[:, None, None] * r + cols[None, :, None] * c
    uv = np.linalg.lstsq(T[:3, :2], (pts.reshape(-1, 3) - T[:3, 3]).T, rcond=None)[0]
    shape = (len(rows), len(cols))
    out = [ndimage.map_coordinates(a, [uv[1], uv[0]], order=1, mode="nearest").reshape(shape) for a in arrays]
    return np.stack(out).astype(np.float32)
