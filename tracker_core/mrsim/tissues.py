"""Tissue classes of the phantom and their MR properties as a function of field strength.

Relaxation times (ms): breast fat and fibroglandular tissue at 3 T from Edden et al. JMRI 2010 (fat T1 423,
T2 154; fibroglandular T1 1680, T2 71); at 1.5 T approximately Rakow-Penner et al. JMRI 2006 (fat T1 ≈ 300,
fibroglandular T1 ≈ 1270, T2 ≈ 57). Skin, muscle, lesion and the marker values are plausible literature-sized
numbers, not measurements. Between and beyond 1.5 and 3 T the values are interpolated linearly in B0
(clamped to ≥ 10 ms).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class Tissue(IntEnum):
    """Label values returned by :meth:`Phantom.tissue_at` (int8)."""

    AIR = 0
    FAT = 1
    FIBROGLANDULAR = 2
    SKIN = 3
    LESION = 4
    MUSCLE = 5
    FIDUCIAL = 6
    NEEDLE = 7


#: Labels that count as breast tissue for :meth:`Phantom.contains` (the needle's skin entry).
BREAST_TISSUES = (Tissue.FAT, Tissue.FIBROGLANDULAR, Tissue.SKIN, Tissue.LESION)


@dataclass(frozen=True)
class Relaxation:
    """T1, T2 (ms) at 1.5 T and 3 T and the relative proton density."""

    t1_15: float
    t2_15: float
    t1_30: float
    t2_30: float
    pd: float

    def at(self, field_strength_T: float) -> tuple[float, float]:
        """(T1, T2) in ms at ``field_strength_T``, linear in B0 through the 1.5 T and 3 T values."""
        f = (field_strength_T - 1.5) / 1.5
        t1 = max(10.0, self.t1_15 + f * (self.t1_30 - self.t1_15))
        t2 = max(10.0, self.t2_15 + f * (self.t2_30 - self.t2_15))
        return t1, min(t2, t1)


#: Water-like compartment of each class; fat is its own compartment (chemically shifted).
RELAXATION: dict[Tissue, Relaxation] = {
    Tissue.FAT: Relaxation(300.0, 160.0, 423.0, 154.0, 0.90),
    Tissue.FIBROGLANDULAR: Relaxation(1270.0, 57.0, 1680.0, 71.0, 0.80),
    Tissue.SKIN: Relaxation(800.0, 45.0, 1000.0, 42.0, 0.70),
    Tissue.LESION: Relaxation(1000.0, 110.0, 1250.0, 105.0, 0.85),
    Tissue.MUSCLE: Relaxation(1000.0, 40.0, 1400.0, 37.0, 0.80),
    # Gadolinium-doped water sphere (registration marker): short T1, long T2, very bright in TrueFISP.
    Tissue.FIDUCIAL: Relaxation(250.0, 200.0, 260.0, 190.0, 1.00),
}


def relaxation_table(field_strength_T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arrays ``(T1_ms, T2_ms, PD)`` indexed by :class:`Tissue` value (air and needle: PD 0)."""
    n = max(int(t) for t in Tissue) + 1
    t1 = np.full(n, 1000.0)
    t2 = np.full(n, 100.0)
    pd = np.zeros(n)
    for tissue, rel in RELAXATION.items():
        t1[int(tissue)], t2[int(tissue)] = rel.at(field_strength_T)
        pd[int(tissue)] = rel.pd
    return t1, t2, pd
