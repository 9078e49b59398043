"""Sampling a volume at patient points and cutting oblique (optionally thick) slices from it.

Pure functions of ``(array[k, j, i], T_patient_voxel)``; :class:`tracker_core.volume.Volume` wraps them.
A voxel covers ±½ index around its centre (docs/conventions.md): points within that of the outermost
centres read the edge voxel, points further out get ``fill_value``. Coordinates within ``SNAP_TOL`` of
an integer index are snapped to it, so resampling a volume on its own grid reproduces it exactly.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike
from scipy import ndimage

from tracker_core.geometry import FloatArray, SlicePose, invert_affine, transform_points

from .errors import VolumeError

#: Voxel-index distance under which a coordinate is treated as exactly on a voxel centre.
SNAP_TOL = 1e-9


def _check_order(order: int) -> int:
    if int(order) != order or not 0 <= int(order) <= 5:
        raise VolumeError(f"interpolation order must be an integer 0..5, got {order!r}")
    return int(order)


def sample_voxel(array: np.ndarray, ijk: ArrayLike, order: int = 1, fill_value: float = 0.0) -> FloatArray:
    """Values at continuous voxel coordinates ``ijk`` (``(..., 3)``, order (i, j, k)); float64, shape ``(...)``.

    ``order`` is the spline order (0 nearest, 1 trilinear, up to 5; orders > 1 prefilter the whole volume
    on every call).
    """
    order = _check_order(order)
    a = np.asarray(array)
    if a.dtype == np.bool_:
        a = a.view(np.uint8)  # masks interpolate as 0/1
    c = np.asarray(ijk, dtype=np.float64)
    if c.shape[-1:] != (3,):
        raise VolumeError(f"voxel coordinates must have shape (..., 3), got {c.shape}")
    lead = c.shape[:-1]
    kji = c.reshape(-1, 3)[:, ::-1].T.copy()  # (3, N) in array axis order (k, j, i)
    r = np.rint(kji)
    snap = np.abs(kji - r) < SNAP_TOL
    kji[snap] = r[snap]
    dims = np.asarray(a.shape, dtype=np.float64)[:, None]
    with np.errstate(invalid="ignore"):
        inside = np.all((kji >= -0.5) & (kji <= dims - 0.5), axis=0)
    np.clip(kji, 0.0, dims - 1.0, out=kji)
    kji[~np.isfinite(kji)] = 0.0
    # map_coordinates interpolates in float64 whatever the input dtype; no copy of the volume needed.
    out = ndimage.map_coordinates(a, kji, order=order, mode="nearest", prefilter=order > 1, output=np.float64)
    out[~inside] = fill_value
    result: FloatArray = out.reshape(lead)
    return result


def sample(array: np.ndarray, T_patient_voxel: FloatArray, points_patient: ArrayLike, order: int = 1,
           fill_value: float = 0.0) -> FloatArray:
    """Values at patient LPS points (``(N, 3)`` or ``(3,)`` mm), trilinear by default."""
    P = np.asarray(points_patient, dtype=np.float64)
    if P.shape[-1:] != (3,):
        raise VolumeError(f"points must have shape (N, 3) in patient mm, got {P.shape}")
    ijk = transform_points(invert_affine(T_patient_voxel, "T_patient_voxel"), P.reshape(-1, 3))
    out: FloatArray = sample_voxel(array, ijk, order, fill_value).reshape(P.shape[:-1])
    return out


def slab_offsets(thickness_mm: float, n_samples: int | None, spacing_ijk: ArrayLike) -> FloatArray:
    """Offsets (mm along the normal) at which a slab is sampled: midpoints of ``n_samples`` equal parts.

    Default ``n_samples``: enough that samples are at most half the smallest voxel spacing apart.
    """
    t = float(thickness_mm)
    if not math.isfinite(t) or t < 0:
        raise VolumeError(f"slab thickness must be a finite number >= 0 mm, got {thickness_mm!r}")
    if t == 0:
        return np.zeros(1)
    if n_samples is None:
        n = max(1, math.ceil(2.0 * t / float(np.min(spacing_ijk))))
    else:
        n = int(n_samples)
        if n != n_samples or n < 1:
            raise VolumeError(f"n_samples must be a positive integer, got {n_samples!r}")
    return np.asarray(-0.5 * t + (np.arange(n) + 0.5) * (t / n), dtype=np.float64)


def reslice(array: np.ndarray, T_patient_voxel: FloatArray, pose: SlicePose, shape: tuple[int, int],
            spacing: ArrayLike, order: int = 1, fill_value: float = 0.0, thickness_mm: float = 0.0,
            n_samples: int | None = None) -> tuple[FloatArray, FloatArray]:
    """A 2D slice ``image[v, u]`` of ``shape = (rows, columns)`` through ``pose``, and its ``T_patient_pixel``.

    ``spacing = (row_spacing, column_spacing)`` mm; ``u`` runs along ``pose.phase``, ``v`` along
    ``pose.read``, centred on ``pose.position``. With ``thickness_mm > 0`` each pixel is the mean over
    the slab ``|w| <= thickness/2`` along the normal (``n_samples`` midpoint samples; samples outside the
    volume count as ``fill_value``), as a thick MR slice integrates its profile.
    """
    if not isinstance(pose, SlicePose):
        raise VolumeError(f"pose must be a SlicePose, got {type(pose).__name__}")
    rows, cols = int(shape[0]), int(shape[1])
    if rows < 1 or cols < 1 or (rows, cols) != tuple(shape):
        raise VolumeError(f"shape must be two positive integers (rows, columns), got {shape!r}")
    T_patient_pixel = pose.T_patient_pixel((rows, cols), spacing)
    T_voxel_pixel = invert_affine(T_patient_voxel, "T_patient_voxel") @ T_patient_pixel
    spacing_ijk = np.linalg.norm(np.asarray(T_patient_voxel, dtype=np.float64)[:3, :3], axis=0)
    offsets = slab_offsets(thickness_mm, n_samples, spacing_ijk)
    v, u = np.mgrid[0:rows, 0:cols].astype(np.float64)
    base = u[..., None] * T_voxel_pixel[:3, 0] + v[..., None] * T_voxel_pixel[:3, 1] + T_voxel_pixel[:3, 3]
    acc = np.zeros((rows, cols), dtype=np.float64)
    for w in offsets:
        acc += sample_voxel(array, base + w * T_voxel_pixel[:3, 2], order, fill_value)
    image: FloatArray = acc / len(offsets) if len(offsets) > 1 else acc
    return image, T_patient_pixel
