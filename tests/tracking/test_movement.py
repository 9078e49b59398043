"""Movement analysis: forward / backward / still, and lateral movement that forces a full update."""

from __future__ import annotations

import numpy as np
import pytest

from tracker_core.localization import NeedleEstimate
from tracker_core.tracking import MovementConfig, analyse_movement

from .synthetic import unit


def _est(entry: np.ndarray, tip: np.ndarray) -> NeedleEstimate:
    return NeedleEstimate(entry_patient=entry, tip_patient=tip, axis_patient=unit(tip - entry), confidence=0.9)


A = unit(np.array([1.0, 0.4, -0.2]))
E0 = np.array([10.0, -5.0, 3.0])
PREV = _est(E0, E0 + 40 * A)
W = unit(np.cross(A, [0.0, 0.0, 1.0]))


@pytest.mark.parametrize(("advance", "kind"), [(5.0, "forward"), (-4.0, "backward"), (0.4, "still"),
                                               (-0.6, "still"), (1.2, "forward")])
def test_classifies_motion_along_the_needle(advance: float, kind: str) -> None:
    m = analyse_movement(PREV, _est(E0, E0 + (40 + advance) * A))
    assert m.kind == kind
    assert m.axial_mm == pytest.approx(advance)
    assert m.lateral_mm == pytest.approx(0.0, abs=1e-9) and not m.moved_laterally


def test_noise_below_the_thresholds_is_still_and_not_lateral() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        e = E0 + rng.normal(0, 0.25, 3)
        t = E0 + 40 * A + rng.normal(0, 0.25, 3)
        m = analyse_movement(PREV, _est(e, t))
        assert m.kind == "still" and not m.moved_laterally


def test_lateral_shift_or_turn_demands_reorientation() -> None:
    shifted = analyse_movement(PREV, _est(E0 + 2.0 * W, E0 + 40 * A + 2.0 * W))
    assert shifted.moved_laterally and shifted.lateral_mm == pytest.approx(2.0)
    turned_tip = E0 + 45 * unit(A + np.tan(np.radians(3.0)) * W)
    turned = analyse_movement(PREV, _est(E0, turned_tip))
    assert turned.kind == "forward" and turned.moved_laterally and turned.angle_deg == pytest.approx(3.0, abs=1e-6)
    loose = MovementConfig(lateral_threshold_mm=5.0, angle_threshold_deg=5.0)
    assert not analyse_movement(PREV, _est(E0 + 2.0 * W, E0 + 40 * A + 2.0 * W), loose).moved_laterally


def test_config_refuses_non_positive_thresholds() -> None:
    with pytest.raises(ValueError, match="axial_threshold_mm"):
        MovementConfig(axial_threshold_mm=0.0)
