"""``Volume``: a 3D image array that carries its geometry.

``array[k, j, i]`` (slice, row, column) and ``T_patient_voxel`` mapping voxel index ``(i, j, k)``
(voxel centres, integer at the centre) to patient LPS mm. See docs/conventions.md.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray, SlicePose, check_affine, invert_affine, orientation_code, transform_points

from . import dicom_io
from . import reslice as _reslice
from .errors import VolumeError

__all__ = ["Volume", "VolumeError"]


@dataclass(eq=False)
class Volume:
    """A 3D scalar image with its voxel→patient transform."""

    array: np.ndarray
    """Image data indexed ``[k, j, i]``."""
    T_patient_voxel: FloatArray
    """4×4: voxel index ``(i, j, k, 1)`` → patient LPS mm; columns 0..2 carry the spacing."""
    meta: dict[str, Any] = field(default_factory=dict)
    """Where the volume came from (for a DICOM series: ``paths`` in slice order, ``series_uid``,
    ``study_uid``, ``frame_of_reference_uid``, ``modality``, ``slice_thickness_mm``, ``rescaled``)."""

    def __post_init__(self) -> None:
        a = np.asarray(self.array)
        if a.ndim != 3:
            raise VolumeError(f"Volume array must be 3D [k, j, i], got shape {a.shape}")
        if min(a.shape) < 1:
            raise VolumeError(f"Volume array must not be empty, got shape {a.shape}")
        self.array = a
        self.T_patient_voxel = check_affine(self.T_patient_voxel, "T_patient_voxel")

    # ------------------------------------------------------------------ construction and I/O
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

    @classmethod
    def from_dicom(cls, paths: str | Path | Iterable[str | Path], series_uid: str | None = None) -> Volume:
        """Read a single-frame MR/CT series (a folder, one file, or a list of files).

        Slices are ordered by IPP projected on the normal (so the voxel frame is right-handed);
        RescaleSlope/Intercept are applied. Raises :class:`VolumeError` naming the file and problem
        (missing IOP/IPP/PixelSpacing, inconsistent spacing, missing slice, mixed series, truncated
        pixel data, non-orthonormal orientation, unreadable file). ``series_uid`` picks one series out of
        a folder that holds several. See :func:`tracker_core.volume.dicom_io.read_dicom_series`.
        """
        array, T, meta = dicom_io.read_dicom_series(paths, series_uid=series_uid)
        return cls(array, T, meta)

    def to_dicom(self, folder: str | Path, **kwargs: Any) -> list[Path]:
        """Write as an MR series (explicit VR little endian, uint16 + rescale); returns the file paths.

        Keyword arguments go to :func:`tracker_core.volume.dicom_io.write_dicom_series`
        (``series_description``, ``patient_name``, ``patient_id``, ``study_uid``, ``series_uid``,
        ``frame_of_reference_uid``, ``series_number``, ``slice_thickness_mm``, ``prefix``, ...).
        """
        if "slice_thickness_mm" not in kwargs and self.meta.get("slice_thickness_mm"):
            kwargs["slice_thickness_mm"] = float(self.meta["slice_thickness_mm"])
        return dicom_io.write_dicom_series(folder, self.array, self.T_patient_voxel, **kwargs)

    # ------------------------------------------------------------------ geometry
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

    @property
    def T_voxel_patient(self) -> FloatArray:
        """4×4: patient LPS mm → continuous voxel index ``(i, j, k)``."""
        return invert_affine(self.T_patient_voxel, "T_patient_voxel")

    @property
    def centre_patient(self) -> FloatArray:
        """Centre of the volume (midpoint of the outermost voxel centres), patient LPS mm."""
        mid = (np.asarray(self.shape_ijk, dtype=np.float64) - 1.0) / 2.0
        return self.voxel_to_patient(mid)

    def voxel_to_patient(self, ijk: ArrayLike) -> FloatArray:
        """Continuous voxel coordinates ``(i, j, k)`` (``(N, 3)`` or ``(3,)``) → patient LPS mm."""
        return transform_points(self.T_patient_voxel, ijk)

    def patient_to_voxel(self, points_patient: ArrayLike) -> FloatArray:
        """Patient LPS mm (``(N, 3)`` or ``(3,)``) → continuous voxel coordinates ``(i, j, k)``."""
        return transform_points(self.T_voxel_patient, points_patient)

    def slice_pose(self, k: int) -> tuple[SlicePose, tuple[int, int], FloatArray]:
        """``(pose, shape, spacing)`` of stored slice ``k``: ``self.reslice(*self.slice_pose(k))`` is
        ``array[k]`` (phase = +i, read = +j; the normal is ``i × j``, i.e. ``±k``)."""
        nk = self.array.shape[0]
        if not 0 <= int(k) < nk:
            raise VolumeError(f"slice index {k} outside 0..{nk - 1}")
        D = self.directions
        if abs(float(D[:, 0] @ D[:, 1])) > 1e-6:
            raise VolumeError("the i and j axes are not orthogonal; a stored slice is not a SlicePose")
        rows, cols = int(self.array.shape[1]), int(self.array.shape[2])
        centre = self.voxel_to_patient([(cols - 1) / 2.0, (rows - 1) / 2.0, float(k)])
        pose = SlicePose(centre, np.cross(D[:, 0], D[:, 1]), D[:, 0], D[:, 1])
        return pose, (rows, cols), np.array([self.spacing[1], self.spacing[0]])

    # ------------------------------------------------------------------ sampling
    def sample(self, points_patient: ArrayLike, order: int = 1, fill_value: float = 0.0) -> FloatArray:
        """Interpolated values (float64) at patient LPS points ``(N, 3)`` / ``(3,)``; trilinear by
        default; points more than half a voxel outside the volume get ``fill_value``."""
        return _reslice.sample(self.array, self.T_patient_voxel, points_patient, order, fill_value)

    def reslice(self, pose: SlicePose, shape: tuple[int, int], spacing: ArrayLike, order: int = 1, *,
                fill_value: float = 0.0, thickness_mm: float = 0.0, n_samples: int | None = None
                ) -> tuple[FloatArray, FloatArray]:
        """Oblique slice ``image[v, u]`` (float64) through ``pose`` and its ``T_patient_pixel``.

        ``shape = (rows, columns)``, ``spacing = (row_spacing, column_spacing)`` mm; ``u`` along
        ``pose.phase``, ``v`` along ``pose.read``. ``thickness_mm > 0`` averages across the slab
        (see :meth:`reslice_slab`).
        """
        return _reslice.reslice(self.array, self.T_patient_voxel, pose, shape, spacing, order, fill_value,
                                thickness_mm, n_samples)

    def reslice_slab(self, pose: SlicePose, shape: tuple[int, int], spacing: ArrayLike, thickness_mm: float,
                     n_samples: int | None = None, order: int = 1, fill_value: float = 0.0
                     ) -> tuple[FloatArray, FloatArray]:
        """Thick slice: each pixel is the mean over ``|w| <= thickness_mm / 2`` along the normal
        (``n_samples`` midpoint samples, default spaced at most half the smallest voxel spacing)."""
        return _reslice.reslice(self.array, self.T_patient_voxel, pose, shape, spacing, order, fill_value,
                                thickness_mm, n_samples)

    def __repr__(self) -> str:
        sp = ", ".join(f"{s:.4g}" for s in self.spacing)
        o = ", ".join(f"{x:.2f}" for x in self.T_patient_voxel[:3, 3])
        return (f"Volume(shape[k,j,i]={tuple(self.array.shape)}, spacing_ijk=({sp}) mm, "
                f"orientation={self.orientation}, origin_lps=({o}) mm, dtype={self.array.dtype})")
