"""bench axis-insertion on the real simulated suite: one needle, two depths, every estimate scored."""

from __future__ import annotations

import numpy as np

from console.bench.axis_insertion import one_trial


def test_one_trial_scores_estimates_at_each_depth_against_the_simulators_needle() -> None:
    row = one_trial(0, steps=1, step_mm=5.0, estimates=1, fusion=True, width_tilt=0.25, segmenter=None)
    steps = {r["step"] for r in row["estimates"]}
    assert steps == {0, 1}  # the initial 10 mm and one 5 mm step further
    ax = np.array([r["axis_error_deg"] for r in row["estimates"]])
    tip = np.array([r["tip_error_mm"] for r in row["estimates"]])
    # Real estimates of the real needle: within a few degrees and millimetres (not NaN, not a different needle).
    assert np.all(np.isfinite(ax)) and ax.max() < 10.0
    assert np.all(np.isfinite(tip)) and tip.max() < 10.0
    assert row["n_estimates"] == len(row["estimates"]) >= 2
    assert row["axis_error_deg_mean"] == float(ax.mean())
    # The needle really went in by the step (the request is made on a paused procedure; refused while
    # tracking, it once left every "depth" at the initial 10 mm): the simulator's insertion joint moved by
    # the step, less the few per cent skipping loses.
    by_step = {r["step"]: r["insertion_joint_mm"] for r in row["estimates"]}
    assert 4.0 <= by_step[1] - by_step[0] <= 5.0 + 1e-9
    # The scenario's guide skips were injected (seed 0: 12 pitch steps, 6°): the FK direction is several
    # degrees off the simulator's needle, as in the hit-rate runs (without them it was 0.5° off).
    assert row["fk_axis_error_deg"] is not None and 3.0 <= row["fk_axis_error_deg"] < 9.0
