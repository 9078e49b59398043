"""The titanium needle: geometry and its closed-form susceptibility field (physics.md).

Field model (relative to the demodulated background, Lorentz-corrected, small-χ limit). The needle is a
rod of radius ``a`` from the hub ``H = tip − length·direction`` to the tip ``T``, uniformly magnetised by
B0 (``M = Δχ·B0/μ0``). The magnetisation splits into

* a transverse part (``sinθ``): a line of 2D dipoles; for an infinitely long rod it gives exactly
  ``ΔBz = (Δχ/2)·B0·sin²θ·(a/r)²·cos 2φ`` outside. The finite rod integrates the 3D dipole field along the
  segment in closed form, so the field falls off smoothly beyond the tip and the hub;
* an axial part (``cosθ``): it has no field outside an infinite rod; for a finite one it is a magnetic
  charge ``±M·cosθ·πa²`` on the end faces, giving the tip term ``ΔBz ≈ (Δχ·B0·a²·cosθ/4)·(ẑ·r̂)/r²``
  (the "blooming ball" near parallel to B0). The charge is softened over the face
  (``r² → r² + 0.43·a²``), which matches the exact on-axis disc result within 3 % at 1–2 radii.

Inside the metal ``ΔBz = (Δχ/6)·B0·(3cos²θ − 1)`` (no protons: the simulator gives it no signal).
Everything here is in patient LPS mm; ``b0_dir`` is the unit B0 direction in the same frame.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray

from .constants import DELTA_CHI_TITANIUM, needle_gauge_diameter_mm

#: Softening of the end-face charge, in units of a² (see the module docstring).
TIP_SOFTENING = 0.43


class NeedleError(ValueError):
    """A needle that cannot be simulated (bad gauge, zero direction, non-finite pose...)."""


def _vec3(v: ArrayLike, name: str) -> FloatArray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise NeedleError(f"Needle.{name} must be 3 finite numbers (patient mm), got {np.asarray(v).tolist()}")
    return a


class Needle:
    """A straight titanium needle in patient LPS mm.

    ``direction_patient`` is the unit vector from the hub toward the tip (normalised here); the shaft runs
    from ``tip − length_mm·direction`` (the hub end) to ``tip``. ``gauge`` picks the outer diameter
    (:func:`needle_gauge_diameter_mm`) unless ``diameter_mm`` is given. ``delta_chi`` is the volume
    susceptibility relative to tissue (titanium by default). Immutable after construction.

    ``tip_shape``: ``"flat"`` (the closed form's end face), ``"conical"`` (trocar-like point of half-angle
    ``tip_angle_deg``) or ``"bevel"`` (one face at ``tip_angle_deg`` to the axis). ``tip_model``:
    ``"closed_form"`` or ``"dipole"`` (add the Fourier-dipole tip correction of
    :mod:`tracker_core.mrsim.tip_field`; computed once per geometry, ~2 s). Shaped tips always use
    ``"dipole"``. ``tip_patient`` is the tip on the axis (for a bevel, its point lies one radius off-axis).
    """

    __slots__ = ("delta_chi", "diameter_mm", "direction_patient", "gauge", "length_mm", "radius_mm",
                 "tip_angle_deg", "tip_model", "tip_patient", "tip_shape")

    tip_patient: FloatArray
    direction_patient: FloatArray
    length_mm: float
    gauge: int
    diameter_mm: float
    delta_chi: float
    radius_mm: float
    tip_shape: str
    tip_angle_deg: float
    tip_model: str

    def __init__(self, tip_patient: ArrayLike, direction_patient: ArrayLike, length_mm: float = 150.0,
                 gauge: int = 14, diameter_mm: float | None = None,
                 delta_chi: float = DELTA_CHI_TITANIUM, *, tip_shape: str = "flat", tip_angle_deg: float = 30.0,
                 tip_model: str = "closed_form") -> None:
        tip = _vec3(tip_patient, "tip_patient")
        d = _vec3(direction_patient, "direction_patient")
        n = float(np.linalg.norm(d))
        if n < 1e-9:
            raise NeedleError("Needle.direction_patient has zero length")
        if not (isinstance(length_mm, int | float) and math.isfinite(length_mm) and length_mm > 0):
            raise NeedleError(f"Needle.length_mm must be > 0, got {length_mm!r}")
        if diameter_mm is None:
            try:
                dia = needle_gauge_diameter_mm(gauge)
            except ValueError as exc:
                raise NeedleError(f"Needle.gauge: {exc}") from None
        else:
            dia = float(diameter_mm)
            if not (math.isfinite(dia) and 0 < dia < 20):
                raise NeedleError(f"Needle.diameter_mm must be in (0, 20) mm, got {diameter_mm!r}")
        if not (math.isfinite(delta_chi) and abs(delta_chi) < 1e-2):
            raise NeedleError(f"Needle.delta_chi must be a small susceptibility difference, got {delta_chi!r}")
        if tip_shape not in ("flat", "conical", "bevel"):
            raise NeedleError(f"Needle.tip_shape must be 'flat', 'conical' or 'bevel', got {tip_shape!r}")
        if tip_model not in ("closed_form", "dipole"):
            raise NeedleError(f"Needle.tip_model must be 'closed_form' or 'dipole', got {tip_model!r}")
        if not (math.isfinite(tip_angle_deg) and 5.0 <= tip_angle_deg <= 80.0):
            raise NeedleError(f"Needle.tip_angle_deg must be in [5, 80] degrees, got {tip_angle_deg!r}")
        if tip_shape != "flat":
            tip_model = "dipole"
        tip.setflags(write=False)
        dn = d / n
        dn.setflags(write=False)
        for name, value in (("tip_patient", tip), ("direction_patient", dn), ("length_mm", float(length_mm)),
                            ("gauge", int(gauge)), ("diameter_mm", dia), ("delta_chi", float(delta_chi)),
                            ("radius_mm", 0.5 * dia), ("tip_shape", tip_shape),
                            ("tip_angle_deg", float(tip_angle_deg)), ("tip_model", tip_model)):
            object.__setattr__(self, name, value)

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(f"Needle is immutable (tried to set {name})")

    def __repr__(self) -> str:
        t = ", ".join(f"{x:.2f}" for x in self.tip_patient)
        d = ", ".join(f"{x:.3f}" for x in self.direction_patient)
        return (f"Needle(tip_patient=({t}) mm, direction_patient=({d}), length_mm={self.length_mm:g}, "
                f"gauge={self.gauge}, diameter_mm={self.diameter_mm:.2f})")

    @classmethod
    def from_entry(cls, entry_patient: ArrayLike, tip_patient: ArrayLike, **kwargs: object) -> Needle:
        """A needle whose axis passes through ``entry_patient`` and ends at ``tip_patient``."""
        e = _vec3(entry_patient, "entry_patient")
        t = _vec3(tip_patient, "tip_patient")
        return cls(t, t - e, **kwargs)  # type: ignore[arg-type]

    @property
    def hub_patient(self) -> FloatArray:
        """The hub end of the shaft, ``tip − length·direction`` (patient mm)."""
        out: FloatArray = self.tip_patient - self.length_mm * self.direction_patient
        return out

    def angle_to_deg(self, b0_dir: ArrayLike) -> float:
        """Angle θ between the needle axis and the (unit) ``b0_dir``, in degrees within [0, 90]."""
        b = np.asarray(b0_dir, dtype=np.float64).reshape(3)
        c = abs(float(self.direction_patient @ b) / float(np.linalg.norm(b)))
        return math.degrees(math.acos(min(1.0, c)))

    def entry_in(self, phantom: object, step_mm: float = 0.25) -> FloatArray | None:
        """The physical skin entry point (patient mm): where the shaft, followed from the hub toward the
        tip, first enters breast tissue (``phantom.contains``); ``None`` if no point of the shaft is in it.

        Found by stepping ``step_mm`` along the shaft, then bisecting to ~1 µm.
        """
        contains = phantom.contains  # type: ignore[attr-defined]
        n = max(2, math.ceil(self.length_mm / step_mm) + 1)
        s = np.linspace(0.0, self.length_mm, n)
        pts = self.hub_patient[None, :] + s[:, None] * self.direction_patient[None, :]
        inside = np.asarray(contains(pts), dtype=bool)
        if not inside.any():
            return None
        i = int(np.argmax(inside))
        if i == 0:
            return self.hub_patient.copy()
        lo, hi = s[i - 1], s[i]
        for _ in range(20):
            mid = 0.5 * (lo + hi)
            p = self.hub_patient + mid * self.direction_patient
            if bool(np.asarray(contains(p[None, :]))[0]):
                hi = mid
            else:
                lo = mid
        out: FloatArray = self.hub_patient + hi * self.direction_patient
        return out

    def inside(self, points_patient: ArrayLike) -> np.ndarray:
        """Boolean: points within the metal (radius and shaft extent)."""
        P = np.asarray(points_patient, dtype=np.float64).reshape(-1, 3)
        rel = P - self.tip_patient
        t = rel @ self.direction_patient
        rho = rel - t[:, None] * self.direction_patient
        q = np.einsum("ij,ij->i", rho, rho)
        return np.asarray((q < self.radius_mm ** 2) & (t <= 0) & (t >= -self.length_mm))

    def distance_to_axis(self, points_patient: ArrayLike) -> np.ndarray:
        """Distance (mm) from each point to the shaft segment (hub to tip)."""
        P = np.asarray(points_patient, dtype=np.float64).reshape(-1, 3)
        rel = P - self.tip_patient
        t = np.clip(rel @ self.direction_patient, -self.length_mm, 0.0)
        d = rel - t[:, None] * self.direction_patient
        return np.asarray(np.sqrt(np.einsum("ij,ij->i", d, d)))

    def field_relative(self, points_patient: ArrayLike, b0_dir: ArrayLike) -> np.ndarray:
        """ΔBz/B0 (dimensionless) at ``points_patient`` (N, 3) for unit ``b0_dir``; see the module doc."""
        P = np.asarray(points_patient, dtype=np.float64).reshape(-1, 3)
        b = np.asarray(b0_dir, dtype=np.float64).reshape(3)
        b = b / np.linalg.norm(b)
        out, _ = self.field_and_inside(P, b, hub_cutoff_mm=None)
        return np.asarray(out, dtype=np.float64)

    def field_and_inside(self, points_patient: np.ndarray, b0_dir: np.ndarray,
                         hub_cutoff_mm: float | None = 100.0) -> tuple[np.ndarray, np.ndarray]:
        """(ΔBz/B0 as float32, inside-metal mask) in one pass; hub terms only within ``hub_cutoff_mm``."""
        P = np.asarray(points_patient, dtype=np.float64).reshape(-1, 3)
        b = np.asarray(b0_dir, dtype=np.float64).reshape(3)
        out = shaft_and_tip_field(P, self.tip_patient, self.direction_patient, self.length_mm,
                                  self.radius_mm, b, self.delta_chi, hub_cutoff_mm=hub_cutoff_mm,
                                  return_inside=True)
        assert isinstance(out, tuple)
        field, inside = out
        if self.tip_model == "dipole":
            from .tip_field import local_frame, tip_basis, tip_correction

            basis = tip_basis(self.radius_mm, self.tip_shape, self.tip_angle_deg, self.delta_chi)  # type: ignore[arg-type]
            rel = P - self.tip_patient
            near = np.flatnonzero(np.einsum("ij,ij->i", rel, rel) < basis.half_mm ** 2)
            if near.size:
                R = local_frame(self.direction_patient)
                corr, ins = tip_correction(basis, rel[near] @ R.T, R @ b)
                field[near] += corr
                inside[near] = ins
        return field, inside


def _tail_integrals(t: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """∫_t^∞ du (q+u²)^(-3/2), ∫_t^∞ du (q+u²)^(-5/2), ∫_t^∞ u du (q+u²)^(-5/2), in a cancellation-free form.

    For ``t > 0`` (beyond the end of the rod) ``δ = S − t`` is computed as ``q/(S + t)``; for ``t ≤ 0``
    every term is positive. So float32 is accurate to ~1e-6 relative everywhere outside the metal.
    """
    S2 = q + t * t
    S = np.sqrt(S2)
    S3 = S2 * S
    Sp = S + t
    pos = t > 0
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        I3 = np.where(pos, 1.0 / (S * Sp), (S - t) / (q * S))
        delta = q / Sp
        I5_pos = (3 * t + 2 * delta) / (3 * S3 * Sp * (2 * t + delta))
        I5_neg = (2 * S3 - t * (2 * t * t + 3 * q)) / (3 * q * q * S3)
        I5 = np.where(pos, I5_pos, I5_neg)
        J5 = 1.0 / (3 * S3)
    return I3, I5, J5


def shaft_and_tip_field(P: np.ndarray, tip: np.ndarray, d: np.ndarray, length: float, a: float,
                        b: np.ndarray, delta_chi: float, *, hub_cutoff_mm: float | None = None,
                        return_inside: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """ΔBz/B0 of a finite rod (tip ``tip``, unit axis ``d`` hub→tip, ``length``, radius ``a``) for unit B0 ``b``.

    Points inside the metal get the inside value (Δχ/6)(3cos²θ − 1). The hub end's terms are only
    evaluated for points within ``hub_cutoff_mm`` of the hub when given (beyond it their relative size is
    below ``(r/cutoff)²/4`` of the shaft term at distance r). Computed in float32 relative to the tip.
    With ``return_inside`` also returns the inside-metal mask.
    """
    f32 = np.float32
    rel = (np.asarray(P, dtype=np.float64) - tip).astype(f32)
    x, y, z = rel[:, 0], rel[:, 1], rel[:, 2]
    dx, dy, dz = (f32(v) for v in d)
    bx, by, bz = (f32(v) for v in b)
    t = x * dx + y * dy + z * dz
    rx, ry, rz = x - t * dx, y - t * dy, z - t * dz
    q = rx * rx + ry * ry + rz * rz
    cb = float(b @ d)
    s2 = f32(max(0.0, 1.0 - cb * cb))
    rb = rx * bx + ry * by + rz * bz
    a2 = f32(a * a)
    L = f32(length)
    inside = (q < a2) & (t <= 0) & (t >= -L)
    qs = np.maximum(q, f32(1e-6) * a2)
    I3, I5, J5 = _tail_integrals(t, qs)
    soft = f32(TIP_SOFTENING) * a2
    R2t = x * x + y * y + z * z + soft
    relb = x * bx + y * by + z * bz
    k = f32(0.25 * delta_chi * a * a)
    axial = f32(cb) * relb / (R2t * np.sqrt(R2t))
    hub_idx: np.ndarray | None = None
    if hub_cutoff_mm is None:
        hub_idx = None
        th = t + L
        I3b, I5b, J5b = _tail_integrals(th, qs)
        I3 = I3 - I3b
        I5 = I5 - I5b
        J5 = J5 - J5b
        R2h = R2t + L * (2 * t + L)
        axial = axial - f32(cb) * (relb + L * f32(cb)) / (R2h * np.sqrt(R2h))
    else:
        R2h_all = R2t + L * (2 * t + L)
        hub_idx = np.flatnonzero(R2h_all < f32(hub_cutoff_mm) ** 2)
    out = k * (3 * rb * (rb * I5 + f32(cb) * J5) - s2 * I3 + axial)
    if hub_idx is not None and hub_idx.size:
        th = t[hub_idx] + L
        qh = qs[hub_idx]
        I3b, I5b, J5b = _tail_integrals(th, qh)
        rbh = rb[hub_idx]
        R2h = R2t[hub_idx] + L * (2 * t[hub_idx] + L)
        axh = f32(cb) * (relb[hub_idx] + L * f32(cb)) / (R2h * np.sqrt(R2h))
        out[hub_idx] -= k * (3 * rbh * (rbh * I5b + f32(cb) * J5b) - s2 * I3b + axh)
    out[inside] = f32(delta_chi / 6.0 * (3 * cb * cb - 1))
    if return_inside:
        return out, inside
    return out


def infinite_cylinder_field(r_mm: ArrayLike, phi_rad: ArrayLike, theta_rad: float, a_mm: float,
                            delta_chi: float = DELTA_CHI_TITANIUM) -> np.ndarray:
    """Textbook infinite-cylinder ΔBz/B0: outside (Δχ/2)·sin²θ·(a/r)²·cos 2φ, inside (Δχ/6)(3cos²θ − 1)."""
    r = np.asarray(r_mm, dtype=np.float64)
    phi = np.asarray(phi_rad, dtype=np.float64)
    outside = 0.5 * delta_chi * math.sin(theta_rad) ** 2 * (a_mm / np.maximum(r, 1e-12)) ** 2 * np.cos(2 * phi)
    inside_v = delta_chi / 6.0 * (3 * math.cos(theta_rad) ** 2 - 1)
    return np.asarray(np.where(r < a_mm, inside_v, outside))
