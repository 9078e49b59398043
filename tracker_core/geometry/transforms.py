"""Rigid 4×4 transforms named ``T_a_b`` (maps points in frame ``b`` into frame ``a``).

See docs/conventions.md. All functions take and return float64 arrays; points are row vectors
stacked as ``(N, 3)`` (a single ``(3,)`` point is accepted and returned as ``(3,)``).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

Frame = Literal["voxel", "pixel", "patient", "device", "robot", "guide", "ras"]
"""Names of the frames the project uses (docs/conventions.md)."""

FloatArray = NDArray[np.float64]

#: Tolerance on ``R.T @ R == I`` for a rigid transform (scaled frames such as voxel/pixel use
#: :func:`check_affine` instead).
ORTHONORMAL_TOL = 1e-6


class TransformError(ValueError):
    """A 4×4 matrix that is not the transform it claims to be."""


def check_affine(T: ArrayLike, name: str = "T") -> FloatArray:
    """Cast to a float64 4×4 affine with a finite, invertible 3×3 part and last row [0, 0, 0, 1].

    Used for ``T_patient_voxel`` / ``T_patient_pixel``, whose columns carry the spacing in mm.
    """
    A = np.asarray(T, dtype=np.float64)
    if A.shape != (4, 4):
        raise TransformError(f"{name}: expected a 4x4 matrix, got shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise TransformError(f"{name}: contains NaN or infinite values")
    if not np.allclose(A[3], [0.0, 0.0, 0.0, 1.0], atol=1e-12):
        raise TransformError(f"{name}: last row must be [0, 0, 0, 1], got {A[3].tolist()}")
    det = float(np.linalg.det(A[:3, :3]))
    if abs(det) < 1e-12:
        raise TransformError(f"{name}: 3x3 part is singular (det={det:.3g})")
    return A


def check_transform(T: ArrayLike, name: str = "T", tol: float = ORTHONORMAL_TOL) -> FloatArray:
    """Cast and validate a rigid transform: 4×4, finite, last row [0,0,0,1], proper rotation.

    Raises :class:`TransformError` naming ``name`` and what is wrong.
    """
    A = check_affine(T, name)
    R = A[:3, :3]
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > tol:
        raise TransformError(f"{name}: rotation part is not orthonormal (max |RᵀR − I| = {err:.3g})")
    det = float(np.linalg.det(R))
    if det < 0:
        raise TransformError(f"{name}: rotation part is a reflection (det = {det:.6f})")
    return A


def make_transform(R: ArrayLike | None = None, t: ArrayLike | None = None) -> FloatArray:
    """Build ``T`` from a 3×3 rotation (default identity) and a translation in mm (default 0)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_transform(T: ArrayLike, name: str = "T") -> FloatArray:
    """Inverse of a rigid transform (``T_b_a`` from ``T_a_b``), exact for the rigid case."""
    A = check_transform(T, name)
    R = A[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ A[:3, 3]
    return out


def invert_affine(T: ArrayLike, name: str = "T") -> FloatArray:
    """Inverse of a general affine (e.g. ``T_voxel_patient`` from ``T_patient_voxel``)."""
    A = check_affine(T, name)
    out: FloatArray = np.asarray(np.linalg.inv(A), dtype=np.float64)
    out[3] = [0.0, 0.0, 0.0, 1.0]
    return out


def compose(*Ts: ArrayLike) -> FloatArray:
    """``compose(T_a_b, T_b_c, ...) == T_a_b @ T_b_c @ ...``: indices cancel left to right."""
    if not Ts:
        return np.eye(4)
    out = check_affine(Ts[0], "T[0]")
    for i, T in enumerate(Ts[1:], start=1):
        out = out @ check_affine(T, f"T[{i}]")
    return out


def transform_points(T_a_b: ArrayLike, p_b: ArrayLike) -> FloatArray:
    """Map points ``p_b`` (``(N, 3)`` or ``(3,)``) from frame b into frame a."""
    A = check_affine(T_a_b, "T_a_b")
    P = np.asarray(p_b, dtype=np.float64)
    single = P.ndim == 1
    P2 = np.atleast_2d(P)
    if P2.shape[-1] != 3:
        raise ValueError(f"points must have 3 coordinates, got shape {P.shape}")
    out: FloatArray = P2 @ A[:3, :3].T + A[:3, 3]
    return out[0] if single else out


def transform_vectors(T_a_b: ArrayLike, v_b: ArrayLike) -> FloatArray:
    """Map direction vectors (no translation) from frame b into frame a."""
    A = check_affine(T_a_b, "T_a_b")
    V = np.asarray(v_b, dtype=np.float64)
    single = V.ndim == 1
    V2 = np.atleast_2d(V)
    if V2.shape[-1] != 3:
        raise ValueError(f"vectors must have 3 coordinates, got shape {V.shape}")
    out: FloatArray = V2 @ A[:3, :3].T
    return out[0] if single else out


def rotation_about_axis(axis: ArrayLike, angle_rad: float) -> FloatArray:
    """Right-handed rotation matrix about ``axis`` (need not be unit) by ``angle_rad`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(a))
    if n < 1e-12:
        raise ValueError("rotation axis has zero length")
    k = a / n
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    R: FloatArray = np.eye(3) + np.sin(angle_rad) * K + (1.0 - np.cos(angle_rad)) * (K @ K)
    return R


#: RAS = diag(−1, −1, 1) · LPS. The only LPS↔RAS conversion in the project (OpenIGTLink/Slicer boundary).
T_RAS_LPS: FloatArray = np.diag([-1.0, -1.0, 1.0, 1.0])


def lps_to_ras(p_lps: ArrayLike) -> FloatArray:
    """Points in patient LPS mm → RAS mm."""
    return transform_points(T_RAS_LPS, p_lps)


def ras_to_lps(p_ras: ArrayLike) -> FloatArray:
    """Points in RAS mm → patient LPS mm (the same matrix: it is its own inverse)."""
    return transform_points(T_RAS_LPS, p_ras)


def T_device_patient(patient_position: str = "HFS") -> FloatArray:
    """Access-i device frame (DCS) from patient LPS (PCS) for a patient position.

    Head-first supine (the contract's case): x = sag, y = −cor, z = −tra.
    Only ``HFS`` is defined by the contract; any other position must be given as an explicit matrix
    by the site (raising here is better than guessing a sign).
    """
    if patient_position.upper() != "HFS":
        raise ValueError(
            f"patient position {patient_position!r}: only HFS is defined; pass T_device_patient explicitly"
        )
    return np.diag([1.0, -1.0, -1.0, 1.0])


_AXIS_LETTERS = (("L", "R"), ("P", "A"), ("S", "I"))


def orientation_code(T_patient_index: ArrayLike) -> str:
    """Three-letter code of where each index axis points in LPS, e.g. ``"LPS"`` or ``"PIR"``.

    Letter k names the patient direction the k-th index axis (i, j, k) increases toward most.
    """
    A = check_affine(T_patient_index, "T_patient_index")
    letters = []
    for col in range(3):
        v = A[:3, col]
        ax = int(np.argmax(np.abs(v)))
        letters.append(_AXIS_LETTERS[ax][0] if v[ax] > 0 else _AXIS_LETTERS[ax][1])
    return "".join(letters)
