"""Robot-to-patient registration from MR-visible fiducial spheres on the robot base.

1. :func:`detect_fiducials` finds bright 3D blobs of the sphere's size in a pre-op volume given as a raw
   array ``[k, j, i]`` plus ``T_patient_voxel`` (voxel index (i, j, k) → patient LPS mm), with sub-voxel
   intensity-weighted centres.
2. :func:`match_layout` labels the detections with the layout's fiducials without knowing the order, by
   the pattern of pairwise distances (the shipped layout's distances all differ by >= 3 mm).
3. :func:`kabsch` fits ``T_patient_robot`` and reports per-fiducial residuals and their RMS.
:func:`register_robot` chains the three. This module takes plain arrays (no tracker_core.volume).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from tracker_core.geometry import FloatArray, check_affine, invert_transform, transform_points

from .model_config import RobotModelConfig


class RegistrationError(ValueError):
    """Registration could not be done; the message says why."""


class TooFewFiducialsError(RegistrationError):
    """Fewer fiducials were found (or matched) than a rigid fit needs."""


class AmbiguousFiducialsError(RegistrationError):
    """The detections match the layout in more than one way."""


@dataclass(frozen=True)
class FiducialDetections:
    """Blob centres found in a volume."""

    #: (N, 3) centres in patient LPS mm, strongest first.
    centres_patient_mm: FloatArray
    #: (N,) peak contrast above the local background (volume intensity units).
    contrast: FloatArray
    #: (N,) blob volume (mm³) above half contrast, to compare with the sphere's.
    volume_mm3: FloatArray


@dataclass(frozen=True)
class RegistrationResult:
    """``T_patient_robot`` from matched fiducials, with its quality."""

    T_patient_robot: FloatArray
    #: (L,) distance (mm) between each layout fiducial mapped to the patient and its detection; NaN if unmatched.
    residuals_mm: FloatArray
    rms_mm: float
    #: detection index for each layout fiducial, -1 where it was not found.
    assignment: NDArray[np.int64]
    detections: FiducialDetections

    @property
    def n_matched(self) -> int:
        return int(np.sum(self.assignment >= 0))

    @property
    def T_robot_patient(self) -> FloatArray:
        """The inverse, as the ``CLB_<id>`` body expects it (``RobotClient.send_registration``)."""
        return invert_transform(self.T_patient_robot, "T_patient_robot")


def detect_fiducials(
    volume: ArrayLike, T_patient_voxel: ArrayLike, diameter_mm: float, *, n_sigma: float = 6.0,
    max_candidates: int = 100, volume_ratio: tuple[float, float] = (0.25, 3.0),
) -> FiducialDetections:
    """Bright spheres of about ``diameter_mm`` in ``volume[k, j, i]``; centres in patient mm.

    A difference-of-Gaussians matched to the sphere size finds peaks above ``n_sigma`` robust standard
    deviations; each peak's centre is refined as the background-subtracted intensity centroid over a
    window a little larger than the sphere; blobs whose half-contrast volume is not within
    ``volume_ratio`` of the sphere's are rejected (noise specks, large bright tissue).
    """
    V = np.asarray(volume, dtype=np.float64)
    if V.ndim != 3:
        raise RegistrationError(f"volume: expected a 3D array [k, j, i], got shape {V.shape}")
    if not np.all(np.isfinite(V)):
        raise RegistrationError("volume: contains NaN or infinite values")
    T = check_affine(T_patient_voxel, "T_patient_voxel")
    if not diameter_mm > 0:
        raise RegistrationError(f"diameter_mm: must be > 0, got {diameter_mm}")
    spacing_ijk = np.linalg.norm(T[:3, :3], axis=0)  # mm per voxel along i, j, k
    spacing_kji = spacing_ijk[::-1]
    r = diameter_mm / 2.0
    s_small = np.maximum(r / 2.0 / spacing_kji, 0.5)
    s_large = 3.0 * s_small
    dog = ndimage.gaussian_filter(V, s_small) - ndimage.gaussian_filter(V, s_large)
    med = float(np.median(dog))
    mad = float(np.median(np.abs(dog - med))) * 1.4826
    thr = med + n_sigma * max(mad, 1e-12 * max(1.0, float(np.max(np.abs(dog)))))
    size = np.maximum(3, np.round(2 * r / spacing_kji).astype(int) | 1)
    peaks = (dog == ndimage.maximum_filter(dog, size=tuple(size))) & (dog > thr)
    idx = np.argwhere(peaks)
    order = np.argsort(-dog[tuple(idx.T)])
    idx = idx[order][: max_candidates * 4]

    half = np.ceil((r * 1.6) / spacing_kji).astype(int) + 1
    sphere_vol = 4.0 / 3.0 * np.pi * r**3
    voxel_vol = float(abs(np.linalg.det(T[:3, :3])))
    centres: list[FloatArray] = []
    contrast: list[float] = []
    vols: list[float] = []
    for p in idx:
        c = p.astype(np.float64)
        ok = True
        for _ in range(3):
            lo = np.maximum(np.floor(c).astype(int) - half - 2, 0)
            hi = np.minimum(np.floor(c).astype(int) + half + 3, V.shape)
            if np.any(hi - lo < 3):
                ok = False
                break
            sub = V[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
            grid = np.stack(np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi, strict=True)], indexing="ij"), -1)
            d_mm = np.linalg.norm((grid - c) * spacing_kji, axis=-1)
            inner = d_mm <= r * 1.6
            shell = (d_mm > r * 1.6) & (d_mm <= r * 1.6 + 2.0 * float(np.max(spacing_kji)))
            if not np.any(shell) or not np.any(inner):
                ok = False
                break
            bg = float(np.median(sub[shell]))
            w = np.clip(sub - bg, 0.0, None) * inner
            if w.sum() <= 0:
                ok = False
                break
            c_new = (grid * w[..., None]).sum(axis=(0, 1, 2)) / w.sum()
            done = float(np.max(np.abs(c_new - c))) < 1e-3
            c = c_new
            if done:
                break
        if not ok:
            continue
        peak = float(np.max(sub[inner])) - bg
        if peak <= 0:
            continue
        blob_vol = float(np.sum((sub - bg > 0.5 * peak) & inner)) * voxel_vol
        # A blob filling the whole window is larger than a sphere of this size.
        if not volume_ratio[0] * sphere_vol <= blob_vol <= volume_ratio[1] * sphere_vol:
            continue
        c_patient = transform_points(T, c[::-1])
        if any(np.linalg.norm(c_patient - q) < r for q in centres):
            continue
        centres.append(c_patient)
        contrast.append(peak)
        vols.append(blob_vol)
        if len(centres) >= max_candidates:
            break
    return FiducialDetections(
        centres_patient_mm=np.array(centres).reshape(-1, 3), contrast=np.array(contrast), volume_mm3=np.array(vols)
    )


def kabsch(p_robot: ArrayLike, p_patient: ArrayLike) -> tuple[FloatArray, FloatArray, float]:
    """Rigid fit ``T_patient_robot`` minimising ``Σ |T p_robot − p_patient|²`` (no reflection).

    Returns (T_patient_robot, per-point residuals in mm, RMS in mm).
    """
    A = np.asarray(p_robot, dtype=np.float64)
    B = np.asarray(p_patient, dtype=np.float64)
    if A.shape != B.shape or A.ndim != 2 or A.shape[1] != 3:
        raise RegistrationError(f"kabsch: expected two (N, 3) arrays of the same shape, got {A.shape} and {B.shape}")
    if len(A) < 3:
        raise TooFewFiducialsError(f"kabsch: a rigid fit needs >= 3 point pairs, got {len(A)}")
    ca, cb = A.mean(axis=0), B.mean(axis=0)
    H = (A - ca).T @ (B - cb)
    U, S, Vt = np.linalg.svd(H)
    if S[1] < 1e-9 * max(S[0], 1e-12):
        raise RegistrationError("kabsch: the points are collinear; the rotation is undetermined")
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cb - R @ ca
    res = np.linalg.norm(A @ R.T + T[:3, 3] - B, axis=1)
    return T, res, float(np.sqrt(np.mean(res**2)))


def match_layout(
    detected_patient: ArrayLike, layout_robot: ArrayLike, *, tol_mm: float = 1.5, min_matched: int = 4,
) -> NDArray[np.int64]:
    """Label detections with layout fiducials by the pairwise-distance pattern (order unknown).

    Returns, for each layout fiducial, the index of its detection or -1 where none matched. Searches for
    the largest assignment whose pairwise distances all agree within ``tol_mm``; among equally large
    ones the lowest Kabsch RMS wins, and a second one nearly as good is an error (ambiguous).
    """
    D = np.asarray(detected_patient, dtype=np.float64).reshape(-1, 3)
    L = np.asarray(layout_robot, dtype=np.float64).reshape(-1, 3)
    min_matched = max(3, min_matched)
    if len(D) < min_matched:
        raise TooFewFiducialsError(
            f"found {len(D)} fiducial candidate(s) in the volume; at least {min_matched} of the "
            f"{len(L)} layout fiducials are needed"
        )
    dD = np.linalg.norm(D[:, None] - D[None], axis=-1)
    dL = np.linalg.norm(L[:, None] - L[None], axis=-1)
    nL, nD = len(L), len(D)
    max_missing = nL - min_matched
    solutions: list[tuple[int, ...]] = []
    best_size = [0]

    def extend(a: list[int], missing: int) -> None:
        i = len(a)
        if i == nL:
            size = nL - missing
            if size > best_size[0]:
                best_size[0] = size
                solutions.clear()
            if size == best_size[0]:
                solutions.append(tuple(a))
            return
        # Bound: even matching every remaining fiducial cannot beat the best.
        if nL - missing < best_size[0]:
            return
        for d in range(nD):
            if d in a:
                continue
            if all(b < 0 or abs(dD[d, b] - dL[i, k]) <= tol_mm for k, b in enumerate(a)):
                a.append(d)
                extend(a, missing)
                a.pop()
        if missing < max_missing:
            a.append(-1)
            extend(a, missing + 1)
            a.pop()

    extend([], 0)
    if best_size[0] < min_matched:
        raise TooFewFiducialsError(
            f"only {best_size[0]} of {len(L)} layout fiducials match the {nD} candidate(s) within "
            f"{tol_mm} mm; at least {min_matched} are needed"
        )
    scored = []
    for sol in solutions:
        a = np.array(sol)
        m = a >= 0
        _, _, rms = kabsch(L[m], D[a[m]])
        scored.append((rms, sol))
    scored.sort()
    if len(scored) > 1 and scored[1][0] < max(1.5 * scored[0][0], 0.5 * tol_mm):
        raise AmbiguousFiducialsError(
            f"the {nD} candidate(s) match the layout in {len(scored)} ways with {best_size[0]} fiducials each "
            f"(RMS {scored[0][0]:.2f} vs {scored[1][0]:.2f} mm); remove spurious blobs or check the layout"
        )
    return np.array(scored[0][1], dtype=np.int64)


def register_points(
    detections: FiducialDetections, layout_robot: ArrayLike, *, tol_mm: float = 1.5, min_matched: int = 4,
) -> RegistrationResult:
    """Match detections to the layout and fit ``T_patient_robot``."""
    L = np.asarray(layout_robot, dtype=np.float64).reshape(-1, 3)
    a = match_layout(detections.centres_patient_mm, L, tol_mm=tol_mm, min_matched=min_matched)
    m = a >= 0
    T, res, rms = kabsch(L[m], detections.centres_patient_mm[a[m]])
    full = np.full(len(L), np.nan)
    full[m] = res
    return RegistrationResult(T_patient_robot=T, residuals_mm=full, rms_mm=rms, assignment=a, detections=detections)


def register_robot(
    volume: ArrayLike, T_patient_voxel: ArrayLike, config: RobotModelConfig, *, tol_mm: float = 1.5,
    min_matched: int = 4,
) -> RegistrationResult:
    """Detect the robot's fiducials (layout and size from ``config``) in a volume and fit ``T_patient_robot``."""
    det = detect_fiducials(volume, T_patient_voxel, config.fiducial_diameter_mm)
    return register_points(det, config.fiducials_robot_mm, tol_mm=tol_mm, min_matched=min_matched)


def layout_pairwise_gaps(layout_robot: ArrayLike) -> float:
    """Smallest difference (mm) between any two pairwise distances of a layout (its matching margin)."""
    L = np.asarray(layout_robot, dtype=np.float64).reshape(-1, 3)
    d = sorted(float(np.linalg.norm(L[a] - L[b])) for a, b in itertools.combinations(range(len(L)), 2))
    return float(np.min(np.diff(d)))
