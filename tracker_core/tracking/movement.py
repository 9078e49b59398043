"""Movement analysis: did the tip go forward, backward or stay, and did the needle move across?

From two successive estimates: the tip's displacement along the previous axis (forward > +threshold,
backward < −threshold, else still), its displacement across the axis, and the change of the axis's
direction. Thresholds sit above the estimate's noise (docs/tracking.md). A needle that moved only along
its own axis stays in the refined plane, so the tracker skips re-estimating the orientation (the
"refined-only" update path); any lateral movement or turn sends it back to the two cross-sections.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from tracker_core.localization import NeedleEstimate

MovementKind = Literal["forward", "backward", "still"]


@dataclass(frozen=True)
class MovementConfig:
    """Thresholds (above the localisation noise)."""

    axial_threshold_mm: float = 1.0
    """Tip displacement along the axis that counts as forward/backward."""
    lateral_threshold_mm: float = 1.5
    """Tip (or entry) displacement across the axis that counts as lateral movement."""
    angle_threshold_deg: float = 2.0
    """Change of axis direction that counts as a turn."""

    def __post_init__(self) -> None:
        for name in ("axial_threshold_mm", "lateral_threshold_mm", "angle_threshold_deg"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"MovementConfig.{name} must be > 0, got {v}")


@dataclass(frozen=True)
class Movement:
    """How the needle moved between two estimates."""

    kind: MovementKind
    axial_mm: float
    """Signed tip displacement along the previous axis (positive = deeper)."""
    lateral_mm: float
    """Largest displacement across the previous axis of the tip and the entry (mm)."""
    angle_deg: float
    """Angle between the previous and the new axis."""
    moved_laterally: bool
    """True if the lateral or angular change passed its threshold: the orientation must be re-estimated."""


def analyse_movement(previous: NeedleEstimate, current: NeedleEstimate,
                     config: MovementConfig | None = None) -> Movement:
    """Classify the movement from ``previous`` to ``current``."""
    c = config or MovementConfig()
    a = previous.axis_patient
    d_tip = current.tip_patient - previous.tip_patient
    axial = float(d_tip @ a)
    lat_tip = float(np.linalg.norm(d_tip - axial * a))
    # The entry's lateral displacement: the new entry's distance from the previous axis line.
    x = current.entry_patient - previous.entry_patient
    lat_entry = float(np.linalg.norm(x - float(x @ a) * a))
    lateral = max(lat_tip, lat_entry)
    ang = float(np.degrees(np.arccos(np.clip(float(current.axis_patient @ a), -1.0, 1.0))))
    kind: MovementKind = "still"
    if axial > c.axial_threshold_mm:
        kind = "forward"
    elif axial < -c.axial_threshold_mm:
        kind = "backward"
    moved = lateral > c.lateral_threshold_mm or ang > c.angle_threshold_deg
    return Movement(kind, axial, lateral, ang, moved)
