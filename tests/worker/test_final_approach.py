"""The final approach's depth from several still positions through the odometer (bracketed_to_go)."""

from __future__ import annotations

import pytest

from console.worker.procedure import ProcedureConfig, bracketed_to_go


def test_positions_on_one_side_of_the_target_say_nothing_together() -> None:
    assert bracketed_to_go([(60.0, 3.0), (62.0, 1.2)], 62.0, 0.75) is None
    assert bracketed_to_go([(60.0, -1.0), (59.0, -0.9)], 59.0, 0.75) is None
    # Within the tolerance is on neither side.
    assert bracketed_to_go([(60.0, 0.5), (61.0, -1.0)], 61.0, 0.75) is None


def test_a_dithering_pair_is_resolved_between_them() -> None:
    # Sphere seed 100012's final approach (sixteenth session): at the deeper position the still tips said 1.0 mm
    # beyond the target, so the needle was pulled back 1.25 mm; there they said 1.5 mm short, and the needle went
    # back to the deeper one, three times over. Each implies the target at its own depth; together, between.
    deep, shallow = 70.0, 68.75
    got = bracketed_to_go([(deep, -1.0), (shallow, 1.5)], shallow, 0.75)
    assert got == pytest.approx(((deep - 1.0) + (shallow + 1.5)) / 2 - shallow)  # 0.875 mm to go
    assert 0 < got < 1.5  # not back to the deeper position
    # From the deeper position the same evidence asks for a pull-back of 0.375 mm: within the tolerance, reached.
    assert abs(bracketed_to_go([(deep, -1.0), (shallow, 1.5)], deep, 0.75)) <= ProcedureConfig().depth_tolerance_mm


def test_the_odometer_carries_each_position_to_the_current_one() -> None:
    # Three positions whose estimates agree on the target at 65.0 mm of odometer: it is 65 - at to go from anywhere.
    pos = [(66.0, -1.0), (63.5, 1.5), (64.2, 0.8)]
    for at in (66.0, 63.5, 64.2):
        assert bracketed_to_go(pos, at, 0.75) == pytest.approx(65.0 - at)
