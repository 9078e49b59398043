"""Sequence parameters and steady-state signal equations (bSSFP after Xiang & Hoff 2014, spoiled GRE).

Conventions: off-resonance ``df_hz`` is the spin's precession frequency relative to the demodulation
frequency; the complex transverse magnetisation is ``Mx + i·My`` in units of M0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

SequenceKind = Literal["bssfp", "gre"]


class SequenceError(ValueError):
    """Sequence parameters that make no physical sense; the message names the field and value."""


@dataclass(frozen=True)
class SequenceParams:
    """What the scanner is told to run. Times in ms, angles in degrees, bandwidths in Hz.

    ``bandwidth_hz_per_px`` is the readout bandwidth per pixel (a spin ``Δf`` off resonance moves
    ``Δf / bandwidth_hz_per_px`` pixels along the read direction, times ``readout_sign``);
    ``rf_bandwidth_hz`` is the excitation bandwidth (slice-select shift ``Δz = Δf·thickness/BW_RF``; spins
    beyond it are not excited). ``noise_sigma`` is the standard deviation of the complex Gaussian noise per
    channel in image units (tissue signal is ~100–1000).
    """

    kind: SequenceKind = "bssfp"
    TR_ms: float = 3.0
    TE_ms: float = 1.5
    flip_deg: float = 40.0
    bandwidth_hz_per_px: float = 1000.0
    rf_bandwidth_hz: float = 2500.0
    phase_cycle_deg: float = 180.0
    readout_sign: int = 1
    noise_sigma: float = 6.0
    name: str = "bSSFP 2D"

    def __post_init__(self) -> None:
        if self.kind not in ("bssfp", "gre"):
            raise SequenceError(f"SequenceParams.kind must be 'bssfp' or 'gre', got {self.kind!r}")
        for field in ("TR_ms", "TE_ms", "flip_deg", "bandwidth_hz_per_px", "rf_bandwidth_hz",
                      "phase_cycle_deg", "noise_sigma"):
            v = getattr(self, field)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise SequenceError(f"SequenceParams.{field} must be a finite number, got {v!r}")
        if self.TR_ms <= 0:
            raise SequenceError(f"SequenceParams.TR_ms must be > 0, got {self.TR_ms}")
        if not 0 < self.TE_ms <= self.TR_ms:
            raise SequenceError(f"SequenceParams.TE_ms must be in (0, TR_ms={self.TR_ms}], got {self.TE_ms}")
        if not 0 < self.flip_deg <= 180:
            raise SequenceError(f"SequenceParams.flip_deg must be in (0, 180], got {self.flip_deg}")
        if self.bandwidth_hz_per_px <= 0:
            raise SequenceError(f"SequenceParams.bandwidth_hz_per_px must be > 0, got {self.bandwidth_hz_per_px}")
        if self.rf_bandwidth_hz <= 0:
            raise SequenceError(f"SequenceParams.rf_bandwidth_hz must be > 0, got {self.rf_bandwidth_hz}")
        if self.readout_sign not in (1, -1):
            raise SequenceError(f"SequenceParams.readout_sign must be +1 or -1, got {self.readout_sign!r}")
        if self.noise_sigma < 0:
            raise SequenceError(f"SequenceParams.noise_sigma must be >= 0, got {self.noise_sigma}")

    @classmethod
    def bssfp_2d(cls, **overrides: object) -> SequenceParams:
        """The paper's real-time 2D bSSFP: flip 40°, TR 3.0 ms (TE = TR/2), 1000 Hz/px (192×192, 1.5 mm, 5 mm)."""
        return replace(cls(), **overrides)  # type: ignore[arg-type]

    @classmethod
    def truefisp_3d(cls, **overrides: object) -> SequenceParams:
        """The paper's pre-operative 3D TrueFISP (192×192×128, 1.5 mm isotropic): TR 3.7 ms, flip 40°."""
        base = cls(kind="bssfp", TR_ms=3.74, TE_ms=1.87, flip_deg=40.0, bandwidth_hz_per_px=650.0,
                   rf_bandwidth_hz=8000.0, noise_sigma=3.0, name="TrueFISP 3D")
        return replace(base, **overrides)  # type: ignore[arg-type]

    @classmethod
    def gre_2d(cls, **overrides: object) -> SequenceParams:
        """A spoiled gradient echo for comparison (TR 8 ms, TE 4 ms, flip 20°)."""
        base = cls(kind="gre", TR_ms=8.0, TE_ms=4.0, flip_deg=20.0, bandwidth_hz_per_px=500.0,
                   rf_bandwidth_hz=2000.0, name="GRE 2D")
        return replace(base, **overrides)  # type: ignore[arg-type]

    def as_dict(self) -> dict[str, object]:
        return {"kind": self.kind, "TR_ms": self.TR_ms, "TE_ms": self.TE_ms, "flip_deg": self.flip_deg,
                "bandwidth_hz_per_px": self.bandwidth_hz_per_px, "rf_bandwidth_hz": self.rf_bandwidth_hz,
                "phase_cycle_deg": self.phase_cycle_deg, "readout_sign": self.readout_sign,
                "noise_sigma": self.noise_sigma, "name": self.name}


def bssfp_signal(t1_ms: ArrayLike, t2_ms: ArrayLike, flip_rad: ArrayLike, TR_ms: float, TE_ms: float,
                 df_hz: ArrayLike, phase_cycle_rad: float = math.pi) -> np.ndarray:
    """Complex bSSFP steady-state transverse magnetisation (units of M0) at the echo time.

    Xiang & Hoff, MRM 2014 71:927: with ``θ = 2π·Δf·TR + Δθ`` (Δθ = π for the standard alternating-RF
    sequence: maximum on resonance, dark bands at ``Δf = (k + ½)/TR``)::

        den = (1 − E1 cosα)(1 − E2 cosθ) − E2 (E1 − cosα)(E2 − cosθ)
        Mx = −(1 − E1) E2 sinα sinθ / den,   My = (1 − E1) sinα (1 − E2 cosθ) / den
        M(TE) = (Mx + i My) · exp(i 2π Δf TE) · exp(−TE / T2)

    (at TE = TR/2 this is the formula in physics.md). All array arguments broadcast.
    """
    t1 = np.asarray(t1_ms, dtype=np.float32)
    t2 = np.asarray(t2_ms, dtype=np.float32)
    a = np.asarray(flip_rad, dtype=np.float32)
    df = np.asarray(df_hz, dtype=np.float32)
    E1 = np.exp(np.float32(-TR_ms) / t1)
    E2 = np.exp(np.float32(-TR_ms) / t2)
    theta = np.float32(2e-3 * math.pi * TR_ms) * df + np.float32(phase_cycle_rad)
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(a), np.sin(a)
    den = (1 - E1 * ca) * (1 - E2 * ct) - E2 * (E1 - ca) * (E2 - ct)
    g = (1 - E1) * sa / den
    mx = -g * E2 * st
    my = g * (1 - E2 * ct)
    ph = np.float32(2e-3 * math.pi * TE_ms) * df
    decay = np.exp(np.float32(-TE_ms) / t2)
    c, s = np.cos(ph) * decay, np.sin(ph) * decay
    out = np.empty(np.broadcast(mx, c).shape, dtype=np.complex64)
    out.real = mx * c - my * s
    out.imag = mx * s + my * c
    return out


def gre_signal(t1_ms: ArrayLike, t2star_ms: ArrayLike, flip_rad: ArrayLike, TR_ms: float, TE_ms: float,
               df_hz: ArrayLike) -> np.ndarray:
    """Complex spoiled-GRE signal (Ernst steady state) with T2* decay and off-resonance phase at TE."""
    t1 = np.asarray(t1_ms, dtype=np.float32)
    t2 = np.asarray(t2star_ms, dtype=np.float32)
    a = np.asarray(flip_rad, dtype=np.float32)
    df = np.asarray(df_hz, dtype=np.float32)
    E1 = np.exp(np.float32(-TR_ms) / t1)
    mag = (1 - E1) * np.sin(a) / (1 - E1 * np.cos(a)) * np.exp(np.float32(-TE_ms) / t2)
    ph = np.float32(2e-3 * math.pi * TE_ms) * df
    out = np.empty(np.broadcast(mag, ph).shape, dtype=np.complex64)
    out.real = mag * np.cos(ph)
    out.imag = mag * np.sin(ph)
    return out
