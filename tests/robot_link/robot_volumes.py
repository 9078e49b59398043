"""Synthetic MR-like volumes with bright fiducial spheres, for the registration tests."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from tracker_core.geometry import FloatArray, invert_affine, transform_points


def oblique_T_patient_voxel(spacing_ijk: tuple[float, float, float], origin_mm: ArrayLike,
                            rotvec_deg: ArrayLike) -> FloatArray:
    """A voxel → patient affine with the given spacing, origin (centre of voxel 0) and a tilt."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.deg2rad(np.asarray(rotvec_deg, dtype=float))).as_matrix() @ np.diag(
        spacing_ijk)
    T[:3, 3] = origin_mm
    return T


def render_spheres(shape_kji: tuple[int, int, int], T_patient_voxel: FloatArray, centres_patient: ArrayLike,
                   diameter_mm: float, *, intensity: float = 1000.0, background: float = 200.0,
                   noise_sd: float = 20.0, supersample: int = 3, seed: int = 0) -> FloatArray:
    """Spheres with partial-volume edges (``supersample``³ sub-voxels) on a smooth background plus noise."""
    rng = np.random.default_rng(seed)
    vol = np.full(shape_kji, background, dtype=np.float64)
    _, jj, ii = np.meshgrid(*[np.arange(n) for n in shape_kji], indexing="ij")
    vol += 0.2 * background * np.sin(ii / 17.0) * np.cos(jj / 23.0)  # slow tissue-like variation
    T_voxel_patient = invert_affine(T_patient_voxel)
    r = diameter_mm / 2.0
    spacing = np.linalg.norm(T_patient_voxel[:3, :3], axis=0)
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5
    sub = np.stack(np.meshgrid(offs, offs, offs, indexing="ij"), -1).reshape(-1, 3)  # (i, j, k) offsets
    for c in np.atleast_2d(np.asarray(centres_patient, dtype=float)):
        c_ijk = transform_points(T_voxel_patient, c)
        half = np.ceil(r / spacing).astype(int) + 2
        lo = np.maximum(np.floor(c_ijk).astype(int) - half, 0)
        hi = np.minimum(np.floor(c_ijk).astype(int) + half + 1, np.array(shape_kji)[::-1])
        for k in range(lo[2], hi[2]):
            for j in range(lo[1], hi[1]):
                for i in range(lo[0], hi[0]):
                    pts = transform_points(T_patient_voxel, np.array([i, j, k]) + sub)
                    frac = float(np.mean(np.linalg.norm(pts - c, axis=1) <= r))
                    if frac > 0:
                        vol[k, j, i] += frac * (intensity - background)
    vol += rng.normal(0.0, noise_sd, vol.shape)
    return vol
