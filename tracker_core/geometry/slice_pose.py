"""Slice planes as the scanner sees them: ``SlicePose(position, normal, phase, read)``.

Conventions (docs/conventions.md):

* ``position`` is the centre of the slice in patient LPS mm; ``normal``, ``phase``, ``read`` are unit
  vectors in patient LPS with ``normal = phase × read`` (right-handed).
* Image pixel ``(u, v)`` = (column, row): ``u`` increases along ``phase``, ``v`` along ``read``. So the
  DICOM row cosine (direction of increasing column index) is ``phase``, the column cosine is ``read``,
  and the DICOM normal (row × column) equals ``normal``.
* ``spacing`` follows DICOM PixelSpacing order: ``(row_spacing, column_spacing)`` in mm, i.e. the
  spacing along ``read`` first, then along ``phase``. ``shape`` is ``(rows, columns)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .transforms import FloatArray

#: How far from unit length / orthogonality an input may be before it is refused.
ORTHONORMAL_INPUT_TOL = 1e-3


class GeometryError(ValueError):
    """Slice geometry that cannot be used (degenerate, not orthonormal, wrong size)."""


def _vec3(v: ArrayLike, name: str) -> FloatArray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise GeometryError(f"{name}: expected 3 components, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise GeometryError(f"{name}: contains NaN or infinite values")
    return a


def _unit(v: FloatArray, name: str) -> FloatArray:
    n = float(np.linalg.norm(v))
    if n < 1e-9:
        raise GeometryError(f"{name}: zero-length vector")
    return v / n


def largest_component_index(v: ArrayLike, tie_tol: float = 1e-9) -> int:
    """Index of the largest-magnitude component; near-ties go to the lowest index (deterministic)."""
    a = np.abs(np.asarray(v, dtype=np.float64))
    m = float(a.max())
    return int(np.flatnonzero(a >= m - tie_tol)[0])


def _largest_positive(v: FloatArray) -> bool:
    return bool(v[largest_component_index(v)] > 0)


def _any_perpendicular(n: FloatArray) -> FloatArray:
    # The patient axis least aligned with n gives a well-conditioned Gram-Schmidt.
    e = np.zeros(3)
    e[int(np.argmin(np.abs(n)))] = 1.0
    p = e - float(e @ n) * n
    return p / float(np.linalg.norm(p))


@dataclass(frozen=True, eq=False)
class SlicePose:
    """One slice plane: centre and orientation in patient LPS mm.

    Construct with :meth:`from_vectors` (validates), :meth:`from_normal` or :meth:`from_dicom`; the
    plain constructor validates too.
    """

    position: FloatArray
    """Centre of the slice, patient LPS mm (Access-i ``mrSlicePcs.position``)."""
    normal: FloatArray
    """Unit normal, ``phase × read``."""
    phase: FloatArray
    """Unit phase-encoding direction; image columns (u) increase along it."""
    read: FloatArray
    """Unit readout direction; image rows (v) increase along it."""

    def __post_init__(self) -> None:
        pos = _vec3(self.position, "position")
        n = _vec3(self.normal, "normal")
        p = _vec3(self.phase, "phase")
        r = _vec3(self.read, "read")
        for name, v in (("normal", n), ("phase", p), ("read", r)):
            if abs(float(np.linalg.norm(v)) - 1.0) > ORTHONORMAL_INPUT_TOL:
                raise GeometryError(f"{name} is not unit length (|{name}| = {np.linalg.norm(v):.6f})")
        for (a_name, a), (b_name, b) in ((("phase", p), ("read", r)), (("normal", n), ("phase", p)),
                                         (("normal", n), ("read", r))):
            if abs(float(a @ b)) > ORTHONORMAL_INPUT_TOL:
                raise GeometryError(f"{a_name} and {b_name} are not orthogonal (dot = {a @ b:.6f})")
        if float(np.cross(p, r) @ n) < 0:
            raise GeometryError("normal must equal phase × read (got a left-handed triple)")
        # Re-orthonormalise tiny input errors away so downstream maths is exact.
        p = p / np.linalg.norm(p)
        r = r - float(r @ p) * p
        r = r / np.linalg.norm(r)
        n = np.cross(p, r)
        object.__setattr__(self, "position", pos)
        object.__setattr__(self, "normal", n)
        object.__setattr__(self, "phase", p)
        object.__setattr__(self, "read", r)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_vectors(cls, position: ArrayLike, normal: ArrayLike, phase: ArrayLike,
                     read: ArrayLike) -> SlicePose:
        return cls(_vec3(position, "position"), _vec3(normal, "normal"), _vec3(phase, "phase"),
                   _vec3(read, "read"))

    @classmethod
    def from_normal(cls, position: ArrayLike, normal: ArrayLike, read_hint: ArrayLike | None = None
                    ) -> SlicePose:
        """A plane through ``position`` with ``normal``; ``read`` is ``read_hint`` made perpendicular.

        Gram-Schmidt done right: ``read = h − (h·n) n`` then normalised (the paper's ``n − proj`` is a
        typo). Without a hint, the patient axis least aligned with the normal is used. ``phase`` is
        ``read × normal`` so that ``normal = phase × read``.
        """
        n = _unit(_vec3(normal, "normal"), "normal")
        if read_hint is None:
            r = _any_perpendicular(n)
        else:
            h = _unit(_vec3(read_hint, "read_hint"), "read_hint")
            r = h - float(h @ n) * n
            if float(np.linalg.norm(r)) < 1e-6:
                raise GeometryError("read_hint is parallel to the normal; no in-plane direction left")
            r = r / float(np.linalg.norm(r))
        p = np.cross(r, n)
        return cls(_vec3(position, "position"), n, p, r)

    @classmethod
    def from_dicom(cls, image_position: ArrayLike, image_orientation: ArrayLike,
                   pixel_spacing: ArrayLike, shape: tuple[int, int]) -> SlicePose:
        """From DICOM IPP (centre of first pixel), IOP (row cosine, column cosine), PixelSpacing
        (row spacing, column spacing) and ``shape = (Rows, Columns)``."""
        ipp = _vec3(image_position, "ImagePositionPatient")
        iop = np.asarray(image_orientation, dtype=np.float64).reshape(-1)
        if iop.shape != (6,):
            raise GeometryError(f"ImageOrientationPatient: expected 6 values, got {iop.shape[0]}")
        row_cos, col_cos = iop[:3], iop[3:]
        for name, v in (("row cosine", row_cos), ("column cosine", col_cos)):
            if abs(float(np.linalg.norm(v)) - 1.0) > ORTHONORMAL_INPUT_TOL:
                raise GeometryError(f"ImageOrientationPatient {name} is not unit length")
        if abs(float(row_cos @ col_cos)) > ORTHONORMAL_INPUT_TOL:
            raise GeometryError("ImageOrientationPatient row and column cosines are not orthogonal")
        sp = np.asarray(pixel_spacing, dtype=np.float64).reshape(-1)
        if sp.shape != (2,) or np.any(sp <= 0):
            raise GeometryError(f"PixelSpacing must be two positive numbers, got {sp.tolist()}")
        rows, cols = int(shape[0]), int(shape[1])
        if rows < 1 or cols < 1:
            raise GeometryError(f"image shape must be positive, got {shape}")
        row_sp, col_sp = float(sp[0]), float(sp[1])
        centre = ipp + 0.5 * (cols - 1) * col_sp * row_cos + 0.5 * (rows - 1) * row_sp * col_cos
        normal = np.cross(row_cos, col_cos)
        return cls(centre, normal, row_cos, col_cos)

    @classmethod
    def nearest_access_i(cls, position: ArrayLike, normal: ArrayLike, phase: ArrayLike, read: ArrayLike,
                         tol: float = ORTHONORMAL_INPUT_TOL) -> SlicePose:
        """The nearest Access-i-conforming pose to a requested (possibly sloppy) geometry.

        Lengths are normalised, a left-handed triple is fixed by flipping the normal, the frame is
        replaced by the nearest rotation (polar decomposition) and the sign rule is applied
        (:meth:`normalized_for_access_i`). Refused with :class:`GeometryError`: zero, NaN or infinite
        vectors, and any pair whose cosine exceeds ``tol`` in magnitude (parallel or clearly skewed
        vectors have no single nearest plane).
        """
        pos = _vec3(position, "position")
        n = _unit(_vec3(normal, "normal"), "normal")
        p = _unit(_vec3(phase, "phase"), "phase")
        r = _unit(_vec3(read, "read"), "read")
        for (a_name, a), (b_name, b) in ((("phase", p), ("read", r)), (("normal", n), ("phase", p)),
                                         (("normal", n), ("read", r))):
            c = float(a @ b)
            if not abs(c) <= tol:
                raise GeometryError(f"{a_name} and {b_name} cannot be made orthonormal: cosine {c:.6f} "
                                    f"exceeds the tolerance {tol:g}")
        if float(np.cross(p, r) @ n) < 0:
            n = -n
        U, _, Vt = np.linalg.svd(np.column_stack([p, r, n]))
        R = U @ Vt
        if float(np.linalg.det(R)) < 0:  # cannot happen for a near-orthonormal right-handed input
            raise GeometryError("geometry is degenerate: nearest frame is a reflection")
        return cls(pos, R[:, 2], R[:, 0], R[:, 1]).normalized_for_access_i()

    # ------------------------------------------------------------------ conversion
    def to_dicom(self, shape: tuple[int, int], spacing: ArrayLike) -> tuple[FloatArray, FloatArray,
                                                                             FloatArray]:
        """``(ImagePositionPatient, ImageOrientationPatient, PixelSpacing)`` for this slice."""
        T = self.T_patient_pixel(shape, spacing)
        iop = np.concatenate([self.phase, self.read])
        return T[:3, 3].copy(), iop, np.asarray(spacing, dtype=np.float64).reshape(2).copy()

    def T_patient_pixel(self, shape: tuple[int, int], spacing: ArrayLike) -> FloatArray:
        """Pixel ``(u, v, w)`` → patient LPS mm; ``(0, 0)`` is the first pixel's centre.

        Columns 0 and 1 are ``phase·column_spacing`` and ``read·row_spacing``; column 2 is the unit
        normal (so ``w`` is the signed distance from the plane in mm).
        """
        sp = np.asarray(spacing, dtype=np.float64).reshape(-1)
        if sp.shape != (2,) or np.any(sp <= 0):
            raise GeometryError(f"spacing must be (row_spacing, column_spacing) > 0, got {sp.tolist()}")
        rows, cols = int(shape[0]), int(shape[1])
        row_sp, col_sp = float(sp[0]), float(sp[1])
        T = np.eye(4)
        T[:3, 0] = self.phase * col_sp
        T[:3, 1] = self.read * row_sp
        T[:3, 2] = self.normal
        T[:3, 3] = self.position - 0.5 * (cols - 1) * col_sp * self.phase - 0.5 * (rows - 1) * row_sp * self.read
        return T

    @property
    def rotation(self) -> FloatArray:
        """3×3 with columns (phase, read, normal): the slice frame's axes in patient LPS."""
        return np.column_stack([self.phase, self.read, self.normal])

    def signed_distance(self, p_patient: ArrayLike) -> FloatArray:
        """Signed distance (mm) of points from the plane, positive along the normal."""
        P = np.asarray(p_patient, dtype=np.float64)
        out: FloatArray = (P - self.position) @ self.normal
        return out

    # ------------------------------------------------------------------ Access-i rules
    def normalized_for_access_i(self) -> SlicePose:
        """The same plane, with the largest-magnitude component of normal, phase and read positive.

        Flips the normal if needed (swapping phase/read keeps ``normal = phase × read``), then picks the
        one of the four in-plane 90° rotations of (phase, read) whose vectors both have a positive
        largest component; exactly one always exists. The plane and its pixels' footprint are
        unchanged; only the in-plane axes are relabelled.
        """
        n, p, r = self.normal, self.phase, self.read
        if not _largest_positive(n):
            n, p, r = -n, r, p  # r × p = −(p × r) = −n_old = n_new
        for pp, rr in ((p, r), (r, -p), (-p, -r), (-r, p)):
            if _largest_positive(pp) and _largest_positive(rr):
                # Sign flips and swaps of an orthonormal triple are exact: skip re-orthonormalising so
                # that normalising twice is bit-for-bit the same as once.
                out = object.__new__(SlicePose)
                for name, value in (("position", self.position), ("normal", n), ("phase", pp), ("read", rr)):
                    object.__setattr__(out, name, np.array(value, dtype=np.float64))
                return out
        raise GeometryError("no in-plane rotation satisfies the Access-i sign rule (ties in the vectors)")

    def normalized_for_access_i_grid(self, shape: tuple[int, int], spacing: ArrayLike
                                     ) -> tuple[SlicePose, tuple[int, int], FloatArray]:
        """:meth:`normalized_for_access_i` plus the image ``shape`` ``(rows, columns)`` and ``spacing``
        ``(row_spacing, column_spacing)`` that keep the same pixel footprint (the same set of pixel
        centres in patient space): when phase and read exchange roles, rows and columns do too."""
        sp = np.asarray(spacing, dtype=np.float64).reshape(-1)
        if sp.shape != (2,) or np.any(sp <= 0):
            raise GeometryError(f"spacing must be (row_spacing, column_spacing) > 0, got {sp.tolist()}")
        rows, cols = int(shape[0]), int(shape[1])
        out = self.normalized_for_access_i()
        if abs(float(out.phase @ self.phase)) > 0.5:
            return out, (rows, cols), sp.copy()
        return out, (cols, rows), sp[::-1].copy()

    def is_access_i_conforming(self, tol: float = 1e-6) -> bool:
        """True if unit, orthogonal, ``normal = phase × read`` and each largest component positive."""
        ok_cross = np.allclose(np.cross(self.phase, self.read), self.normal, atol=tol)
        return bool(ok_cross and all(_largest_positive(v) for v in (self.normal, self.phase, self.read)))

    def __repr__(self) -> str:
        f = lambda v: "[" + ", ".join(f"{x:.3f}" for x in v) + "]"  # noqa: E731
        return (f"SlicePose(position={f(self.position)} mm, normal={f(self.normal)}, "
                f"phase={f(self.phase)}, read={f(self.read)})")

    def allclose(self, other: SlicePose, atol: float = 1e-6) -> bool:
        return all(np.allclose(a, b, atol=atol) for a, b in (
            (self.position, other.position), (self.normal, other.normal),
            (self.phase, other.phase), (self.read, other.read)))
