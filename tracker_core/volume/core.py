"""``Volume``: a 3D image array that carries its geometry.

``array[k, j, i]`` (slice, row, column) and ``T_patient_voxel`` mapping voxel index ``(i, j, k)``
(voxel centres, integer at the centre) to patient LPS mm. See docs/conventions.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray, check_affine, orientation_code


class VolumeError(ValueError):
    """A volume (or the files it is read from) that cannot be used; the message names what and where."""


@dataclass(eq=False)
class Volume:
    """A 3D scalar image with its voxel→patient transform."""

    array: np.ndarray
    """Image data indexed ``[k, j, i]``."""
    T_patient_voxel: FloatArray
    """4×4: voxel index ``(i, j, k, 1)`` → patient LPS mm; columns 0..2 carry the spacing."""

    def __post_init__(self) -> None:
        a = np.asarray(self.array)
        if a.ndim != 3:
            raise VolumeError(f"Volume array must be 3D [k, j, i], got shape {a.shape}")
        self.array = a
        self.T_patient_voxel = check_affine(self.T_patient_voxel, "T_patient_voxel")

    @classmethod
    def from_axes(cls, array: ArrayLike, origin_patient: ArrayLike, spacing_ijk: ArrayLike,
                  directions: ArrayLike | None = None) -> Volume:
        """Build from the centre of voxel (0, 0, 0) in LPS mm, spacing along (i, j, k) in mm and a 3×3
        whose columns are the unit directions of i, j, k in LPS (default identity: an LPS volume)."""
        sp = np.asarray(spacing_ijk, dtype=np.float64).reshape(3)
        D = np.eye(3) if directions is None else np.asarray(directions, dtype=np.float64).reshape(3, 3)
        T = np.eye(4)
        T[:3, :3] = D * sp[None, :]
        T[:3, 3] = np.asarray(origin_patient, dtype=np.float64).reshape(3)
        return cls(np.asarray(array), T)

    @property
    def shape_ijk(self) -> tuple[int, int, int]:
        k, j, i = self.array.shape
        return (i, j, k)

    @property
    def spacing(self) -> FloatArray:
        """Voxel spacing along (i, j, k) in mm."""
        return np.asarray(np.linalg.norm(self.T_patient_voxel[:3, :3], axis=0), dtype=np.float64)

    @property
    def directions(self) -> FloatArray:
        """3×3 whose columns are the unit directions of the i, j, k axes in patient LPS."""
        return np.asarray(self.T_patient_voxel[:3, :3] / self.spacing[None, :], dtype=np.float64)

    @property
    def orientation(self) -> str:
        return orientation_code(self.T_patient_voxel)

    def __repr__(self) -> str:
        sp = ", ".join(f"{s:.4g}" for s in self.spacing)
        o = ", ".join(f"{x:.2f}" for x in self.T_patient_voxel[:3, 3])
        return (f"Volume(shape[k,j,i]={tuple(self.array.shape)}, spacing_ijk=({sp}) mm, "
                f"orientation={self.orientation}, origin_lps=({o}) mm, dtype={self.array.dtype})")
