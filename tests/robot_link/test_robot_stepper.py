"""Pneumatic stepper model: bounded rate, injected skips, pressure-dependent loss, whole-pitch pressure drops."""

from __future__ import annotations

import numpy as np
import pytest

from robot_link import load_robot_config
from robot_link.stepper import StepperBank

CFG = load_robot_config()


def bank(rate: float = 100.0, seed: int = 0, **kw: float) -> StepperBank:
    return StepperBank(CFG.joints, CFG.stepper, step_rate_loaded_hz=rate, step_rate_unloaded_hz=rate, seed=seed,
                       **kw)  # type: ignore[arg-type]


def run(b: StepperBank, seconds: float, dt: float = 0.01, t0: float = 0.0) -> float:
    t = t0
    for _ in range(round(seconds / dt)):
        t += dt
        b.tick(dt, t)
    return t


def test_step_rate_is_bounded() -> None:
    b = bank(rate=30.0)
    b.set_setpoints([200, 0, 0, 0, 0, 0])
    run(b, 1.0)
    assert b.believed[0] == 30 and b.real[0] == 30 and b.moving


def test_loaded_joints_step_slower() -> None:
    b = StepperBank(CFG.joints, CFG.stepper, step_rate_loaded_hz=8.0, step_rate_unloaded_hz=30.0)
    b.set_setpoints([100, 0, 100, 0, 0, 100])  # lateral_x unloaded; height_y and insertion loaded
    run(b, 1.0)
    assert b.believed[0] == 30 and b.believed[2] == 8 and b.believed[5] == 8


def test_injected_skips_lose_exactly_that_many_steps() -> None:
    b = bank()
    b.inject_skip(3, 5)
    b.set_setpoints([0, 0, 0, 20, 0, 0])
    run(b, 1.0)
    assert b.believed[3] == 20 and b.real[3] == 15 and not b.moving


def test_no_loss_at_nominal_pressure_and_loss_rises_as_pressure_falls() -> None:
    st = CFG.stepper
    ps = [st.skip_probability(p) for p in (700.0, 650.0, 500.0, 400.0, 300.0, 100.0)]
    assert ps[0] == ps[1] == 0.0 and ps[-1] == ps[-2] == st.skip_prob_max
    assert ps[1] < ps[2] < ps[3] < ps[4]
    b = bank(rate=1000.0, seed=3)
    b.set_setpoints([200, 0, 0, 0, 0, 0])
    run(b, 1.0)
    assert b.real == b.believed  # nominal supply: nothing lost


def test_random_loss_at_reduced_pressure_matches_the_probability() -> None:
    b = bank(rate=1000.0, seed=1)
    supply = 450.0  # above rack_hold_min: the rack holds, single steps are lost
    p = CFG.stepper.skip_probability(supply)
    assert 0.1 < p < 0.4
    b.pressure_drop(supply, duration_s=100.0, now_s=0.0)
    b.set_setpoints([200, -160, 120, 60, -60, 400])
    run(b, 1.0)
    commanded = sum(abs(v) for v in b.believed)
    lost = sum(abs(bl - r) for bl, r in zip(b.believed, b.real, strict=True))
    assert commanded == 1000
    assert lost / commanded == pytest.approx(p, abs=0.05)  # binomial sd ~0.013


def test_pressure_drop_leaves_the_rack_whole_pitches_behind() -> None:
    for moved in (13, 20, 31):
        b = bank(rate=200.0)
        b.pressure_drop(50.0, duration_s=0.5, now_s=0.0, joints=[1])
        b.set_setpoints([0, moved, 0, 0, 0, 0])
        t = run(b, 0.4)
        assert b.real[1] == 0 and b.believed[1] == moved  # frozen while the count runs
        run(b, 0.3, t0=t)  # pressure back: re-engages where the phase fits
        err = b.believed[1] - b.real[1]
        pitch = CFG.joints[1].pitch_steps
        assert err % pitch == 0 and err == pitch * round(moved / pitch)


def test_rereference_changes_counts_not_the_rack() -> None:
    b = bank()
    b.inject_skip(0, 3)
    b.set_setpoints([10, 0, 0, 0, 0, 0])
    run(b, 0.5)
    b.rereference(b.real)
    assert b.believed == b.real == [7, 0, 0, 0, 0, 0] and not b.moving


def test_stop_halts_immediately() -> None:
    b = bank(rate=50.0)
    b.set_setpoints([100, 0, 0, 0, 0, 0])
    run(b, 0.2)
    b.stop()
    q = b.believed[0]
    run(b, 0.5)
    assert b.believed[0] == q == 10 and not b.moving


def test_rates_must_be_positive() -> None:
    with pytest.raises(ValueError, match="step rates"):
        bank(rate=0.0)
    assert np.isfinite(bank().supply_kPa(0.0))


def test_the_rack_stops_at_the_end_of_its_range_while_the_count_runs_on() -> None:
    b = bank()
    ins = len(CFG.joints) - 1
    top = CFG.joints[ins].max_steps
    # Counts re-referenced 6 steps below the rack (the controller believes it has travel left that it has not).
    b.set_setpoints([0, 0, 0, 0, 0, top - 4])
    run(b, 20.0)
    assert b.real[ins] == b.believed[ins] == top - 4
    b.rereference([0, 0, 0, 0, 0, top - 10])
    b.set_setpoints([0, 0, 0, 0, 0, top])
    run(b, 1.0)
    assert b.believed[ins] == top and b.real[ins] == top  # 4 steps to the stop, then 6 fired against it
    b.set_setpoints([0, 0, 0, 0, 0, top - 2])
    run(b, 1.0)
    assert b.real[ins] == top - 2  # back off the stop: the rack follows again
