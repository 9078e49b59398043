"""Orthogonal planes (axial, coronal, sagittal) of a pre-op volume, in display orientation.

A :class:`PlaneImage` is a 2D image with its ``T_patient_pixel`` (pixel ``(u, v, w)`` → patient LPS mm;
column 2 is the unit normal so ``w`` is mm off the plane). Images are flipped/transposed into the
radiological display convention so the same pixels can be drawn in the side panel and, at their true pose,
in the 3D scene:

* axial: columns toward patient left (+x), rows toward posterior (+y) — anterior at the top,
  the patient's right on the viewer's left;
* coronal: columns toward +x, rows toward the feet (−z) — head at the top;
* sagittal: columns toward posterior (+y), rows toward the feet — anterior on the left, head at the top.

No viser here (pure numpy), so the maths is unit-tested without a browser.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from tracker_core.geometry import FloatArray, invert_affine, transform_points
from tracker_core.volume import Volume

PlaneName = Literal["axial", "coronal", "sagittal"]
PLANES: tuple[PlaneName, ...] = ("axial", "coronal", "sagittal")

#: Patient axis normal to each plane (0 = x L/R, 1 = y A/P, 2 = z H/F).
_NORMAL_AXIS: dict[PlaneName, int] = {"axial": 2, "coronal": 1, "sagittal": 0}
#: Preferred (column direction, row direction) in patient LPS for display.
_DISPLAY_DIRS: dict[PlaneName, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "axial": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    "coronal": ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0)),
    "sagittal": ((0.0, 1.0, 0.0), (0.0, 0.0, -1.0)),
}


@dataclass(frozen=True, eq=False)
class PlaneImage:
    """A 2D image ``[row, column]`` and its geometry."""

    image: np.ndarray
    """Pixel values ``[v, u]`` (rows, columns), the volume's dtype."""
    T_patient_pixel: FloatArray
    """Pixel ``(u, v, w, 1)`` → patient LPS mm; columns 0/1 carry the column/row spacing, column 2 the unit normal."""

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.image.shape[0]), int(self.image.shape[1]))

    @property
    def spacing(self) -> tuple[float, float]:
        """``(row_spacing, column_spacing)`` in mm (DICOM PixelSpacing order)."""
        return (float(np.linalg.norm(self.T_patient_pixel[:3, 1])), float(np.linalg.norm(self.T_patient_pixel[:3, 0])))

    def pixel_of(self, p_patient: np.ndarray) -> FloatArray:
        """``(u, v, w)`` of patient points (``w`` = signed distance from the plane in mm)."""
        return transform_points(invert_affine(self.T_patient_pixel), p_patient)


def voxel_axis_for(volume: Volume, plane: PlaneName) -> int:
    """The voxel axis (0 = i, 1 = j, 2 = k) most aligned with the plane's patient normal axis."""
    D = volume.directions
    return int(np.argmax(np.abs(D[_NORMAL_AXIS[plane], :])))


def n_slices(volume: Volume, plane: PlaneName) -> int:
    return int(volume.shape_ijk[voxel_axis_for(volume, plane)])


def slice_index_of(volume: Volume, plane: PlaneName, p_patient: np.ndarray) -> int:
    """Index (along :func:`voxel_axis_for`) of the slice through ``p_patient``, clipped to the volume."""
    ijk = transform_points(invert_affine(volume.T_patient_voxel), np.asarray(p_patient, dtype=np.float64))
    a = voxel_axis_for(volume, plane)
    return int(np.clip(round(float(ijk[a])), 0, volume.shape_ijk[a] - 1))


def extract_plane(volume: Volume, plane: PlaneName, index: int) -> PlaneImage:
    """The voxel plane ``index`` along :func:`voxel_axis_for` in display orientation."""
    a = voxel_axis_for(volume, plane)
    n = volume.shape_ijk[a]
    if not 0 <= index < n:
        raise IndexError(f"{plane} slice index {index} outside 0..{n - 1}")
    T = volume.T_patient_voxel
    # array is [k, j, i]; voxel axis a (i=0, j=1, k=2) is array axis 2 - a.
    img = np.take(volume.array, index, axis=2 - a)
    in_plane = [x for x in (0, 1, 2) if x != a]  # voxel axes of the remaining array axes, in array order reversed
    # After np.take the remaining array axes are, in order, the voxel axes in decreasing index: rows = larger.
    row_axis, col_axis = max(in_plane), min(in_plane)
    origin = T[:3, :3] @ np.eye(3)[a] * index + T[:3, 3]
    col_vec = T[:3, col_axis].copy()
    row_vec = T[:3, row_axis].copy()
    pref_c, pref_r = (np.asarray(v) for v in _DISPLAY_DIRS[plane])
    cu, ru = col_vec / np.linalg.norm(col_vec), row_vec / np.linalg.norm(row_vec)
    if abs(float(cu @ pref_r)) > abs(float(cu @ pref_c)):  # columns run along the preferred row direction
        img = img.T
        col_vec, row_vec = row_vec, col_vec
        cu, ru = ru, cu
    if float(cu @ pref_c) < 0:
        img = img[:, ::-1]
        origin = origin + (img.shape[1] - 1) * col_vec
        col_vec = -col_vec
    if float(ru @ pref_r) < 0:
        img = img[::-1, :]
        origin = origin + (img.shape[0] - 1) * row_vec
        row_vec = -row_vec
    normal = np.cross(col_vec, row_vec)
    normal /= np.linalg.norm(normal)
    Tp = np.eye(4)
    Tp[:3, 0], Tp[:3, 1], Tp[:3, 2], Tp[:3, 3] = col_vec, row_vec, normal, origin
    return PlaneImage(np.ascontiguousarray(img), Tp)


def crop_to_tissue(volume: Volume, margin_mm: float = 12.0) -> Volume:
    """The volume cropped to the bounding box of everything brighter than the background (tissue and
    fiducials) plus ``margin_mm``: the display planes then show the breast, not the air around it."""
    a = np.asarray(volume.array)
    w, lv = intensity_window(a)
    lo = lv - 0.5 * w
    mask = a > lo + 0.15 * w
    if not mask.any():
        return volume
    idx = [np.flatnonzero(mask.any(axis=tuple(x for x in range(3) if x != ax))) for ax in range(3)]  # k, j, i
    m = np.ceil(margin_mm / volume.spacing[::-1]).astype(int)  # margin in voxels along k, j, i
    lo_kji = [max(int(ix[0]) - int(mm), 0) for ix, mm in zip(idx, m, strict=True)]
    hi_kji = [min(int(ix[-1]) + int(mm) + 1, n) for ix, mm, n in zip(idx, m, a.shape, strict=True)]
    T = volume.T_patient_voxel.copy()
    T[:3, 3] = T[:3, :3] @ np.array([lo_kji[2], lo_kji[1], lo_kji[0]], dtype=np.float64) + T[:3, 3]
    sub = a[lo_kji[0]:hi_kji[0], lo_kji[1]:hi_kji[1], lo_kji[2]:hi_kji[2]]
    return Volume(sub, T)


def intensity_window(volume_or_image: np.ndarray) -> tuple[float, float]:
    """A starting ``(window, level)`` in image units: from the 1st percentile of all voxels (background) to
    the 99th percentile of the tissue (voxels above 10 % of the 99.5th percentile), so that a field of view
    that is mostly air still shows the tissue with contrast."""
    a = np.asarray(volume_or_image, dtype=np.float64)
    sample = a.reshape(-1)[:: max(1, a.size // 200_000)]
    lo, top = (float(x) for x in np.percentile(sample, [1.0, 99.5]))
    tissue = sample[sample > lo + 0.1 * (top - lo)]
    hi = float(np.percentile(tissue, 99.0)) if tissue.size else top
    if hi <= lo:
        hi = lo + 1.0
    return (hi - lo, 0.5 * (hi + lo))


def display_oriented(image: np.ndarray, T_patient_pixel: np.ndarray, masks: list[np.ndarray] | None = None
                     ) -> tuple[np.ndarray, FloatArray, list[np.ndarray]]:
    """An oblique slice flipped / transposed for display: rows run toward the feet (or, for a near-axial
    slice, toward posterior) and columns toward the patient's left (or posterior for a near-sagittal one),
    as far as the slice allows. Returns the image, its updated ``T_patient_pixel`` and the masks (same
    flips). The pixels and their patient positions are unchanged; only the grid is relabelled."""
    T = np.asarray(T_patient_pixel, dtype=np.float64)
    n = T[:3, 2] / np.linalg.norm(T[:3, 2])
    down = np.array([0.0, 1.0, 0.0]) if abs(n[2]) > 0.7 else np.array([0.0, 0.0, -1.0])
    right = np.array([0.0, 1.0, 0.0]) if abs(n[0]) > 0.7 else np.array([1.0, 0.0, 0.0])
    img = np.asarray(image)
    ms = [np.asarray(m) for m in (masks or [])]
    col, row = T[:3, 0].copy(), T[:3, 1].copy()
    origin = T[:3, 3].copy()

    def score(c: np.ndarray, r: np.ndarray) -> float:  # how well the axes line up, up to a flip
        return float(abs(c @ right) / np.linalg.norm(c) + abs(r @ down) / np.linalg.norm(r))

    if score(row, col) > score(col, row):  # transposing puts a better axis along the columns
        img, ms = img.T, [m.T for m in ms]
        col, row = row, col
    if float(col @ right) < 0:
        img, ms = img[:, ::-1], [m[:, ::-1] for m in ms]
        origin = origin + (img.shape[1] - 1) * col
        col = -col
    if float(row @ down) < 0:
        img, ms = img[::-1, :], [m[::-1, :] for m in ms]
        origin = origin + (img.shape[0] - 1) * row
        row = -row
    normal = np.cross(col, row)
    normal /= np.linalg.norm(normal)
    Tp = np.eye(4)
    Tp[:3, 0], Tp[:3, 1], Tp[:3, 2], Tp[:3, 3] = col, row, normal, origin
    return np.ascontiguousarray(img), Tp, [np.ascontiguousarray(m) for m in ms]


def crop_around(image: np.ndarray, T_patient_pixel: np.ndarray, points: list[np.ndarray], *,
                margin_mm: float = 30.0, min_side_mm: float = 80.0
                ) -> tuple[np.ndarray, FloatArray, tuple[slice, slice]]:
    """The part of a slice around ``points`` (patient mm, projected onto the slice): their bounding box grown
    by ``margin_mm`` on every side and to at least ``min_side_mm`` a side, within the image. Returns the
    sub-image, its ``T_patient_pixel`` (same pixels at the same patient positions) and the ``(rows, columns)``
    slices that cut it (to cut masks alike). With no points the whole slice comes back.

    For the 3D scene: a live slice is mostly background around the needle, and every pixel of it drawn
    costs frame time in the browser."""
    img = np.asarray(image)
    T = np.asarray(T_patient_pixel, dtype=np.float64)
    h, w = int(img.shape[0]), int(img.shape[1])
    full = (slice(0, h), slice(0, w))
    if not points:
        return img, T.copy(), full
    col, row = T[:3, 0], T[:3, 1]
    A = np.column_stack([col, row])
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3) - T[:3, 3]
    uv = np.linalg.lstsq(A, P.T, rcond=None)[0]  # (2, N): column and row index of each point's projection
    dc, dr = float(np.linalg.norm(col)), float(np.linalg.norm(row))
    bounds = []
    for k, (n, spacing) in enumerate(((w, dc), (h, dr))):
        lo, hi = float(uv[k].min()) - margin_mm / spacing, float(uv[k].max()) + margin_mm / spacing
        grow = max(0.0, min_side_mm / spacing - (hi - lo)) / 2
        lo, hi = max(0, int(np.floor(lo - grow))), min(n, int(np.ceil(hi + grow)) + 1)
        if hi <= lo:  # the points project outside the image: keep it whole
            return img, T.copy(), full
        bounds.append((lo, hi))
    (c0, c1), (r0, r1) = bounds
    Tc = T.copy()
    Tc[:3, 3] = T[:3, 3] + c0 * col + r0 * row
    return np.ascontiguousarray(img[r0:r1, c0:c1]), Tc, (slice(r0, r1), slice(c0, c1))
