"""Physical constants of the needle simulation (see /work/shared/physics.md for the sources).

Susceptibilities are SI volume susceptibilities (dimensionless, so 1 ppm = 1e-6); frequencies in Hz.
"""

from __future__ import annotations

#: Proton gyromagnetic ratio over 2π, Hz/T.
GAMMA_BAR_HZ_PER_T = 42.57747892e6

#: SI volume susceptibilities (dimensionless).
CHI_TITANIUM = 182e-6
CHI_TISSUE = -9.05e-6
CHI_FAT = -7.79e-6
CHI_AIR = 0.36e-6

#: Titanium relative to soft tissue, the Δχ the needle field is computed with.
DELTA_CHI_TITANIUM = CHI_TITANIUM - CHI_TISSUE

#: Fat–water chemical shift (fat resonates lower), ppm.
FAT_SHIFT_PPM = -3.4

#: Standard needle gauge → outer diameter in mm.
GAUGE_DIAMETER_MM: dict[int, float] = {
    9: 3.76, 10: 3.40, 11: 3.05, 12: 2.77, 13: 2.41, 14: 2.11, 15: 1.83, 16: 1.65, 17: 1.47, 18: 1.27,
    19: 1.07, 20: 0.91, 21: 0.82, 22: 0.72,
}


def needle_gauge_diameter_mm(gauge: int) -> float:
    """Outer diameter (mm) of a standard needle gauge (9G–22G); raises ``ValueError`` for others."""
    if isinstance(gauge, bool) or not isinstance(gauge, int | float) or int(gauge) != gauge:
        raise ValueError(f"needle gauge must be an integer, got {gauge!r}")
    g = int(gauge)
    if g not in GAUGE_DIAMETER_MM:
        raise ValueError(f"needle gauge {g}G is not in the table (known: {min(GAUGE_DIAMETER_MM)}–"
                         f"{max(GAUGE_DIAMETER_MM)}G)")
    return GAUGE_DIAMETER_MM[g]


def fat_shift_hz(field_strength_T: float) -> float:
    """Fat–water chemical shift in Hz at ``field_strength_T`` (≈ −217 Hz at 1.5 T)."""
    return FAT_SHIFT_PPM * 1e-6 * GAMMA_BAR_HZ_PER_T * field_strength_T
