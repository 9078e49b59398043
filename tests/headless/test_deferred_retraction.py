"""A retraction decided on a shallow needle is deferred: it is inserted along its line and re-judged deeper
(ProcedureConfig.min_retract_depth_mm)."""

from __future__ import annotations

import re

import pytest

from console.bench.procedure_runs import run_trial
from console.scenario import FaultSpec, Scenario
from console.worker.procedure import ProcedureConfig

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]


def test_the_deferral_is_on_by_default_at_the_measured_depth():
    assert ProcedureConfig().min_retract_depth_mm == 38.0


def test_a_retraction_on_a_shallow_needle_becomes_an_insertion_step_and_is_decided_again_deeper():
    # Six degrees of pitch lost while aligning (12 steps): the needle's line misses from the first estimates on.
    sc = Scenario(seed=0, step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, volume_duration_s=1.0,
                  faults=(FaultSpec("skip", after_state="planned", params={"joint": "pitch", "steps": 12}),),
                  max_time_s=200.0)
    limit = 38.0  # the measured setting, the default (ProcedureConfig.min_retract_depth_mm)
    rep = run_trial(sc, trace=True, procedure_overrides={"min_retract_depth_mm": limit}).report
    trace = rep["trace"]
    deferred = [i for i, t in enumerate(trace)
                if t["kind"] == "correction" and t["reason"].startswith("retraction deferred")]
    assert deferred, [t for t in trace if t["kind"] == "correction"]
    for i in deferred:
        t = trace[i]
        assert t["action"] in ("continue", "reref")
        # What the paper's rule decided is kept in the reason; the depth is the FK's, in tissue.
        assert re.search(r"\(predicted miss [0-9.]+ mm > [0-9.]+ mm at depth", t["reason"])
        depth = float(re.search(r"the needle is ([0-9.]+) mm in tissue", t["reason"]).group(1))
        assert depth < limit
        # The needle went on inserting: the next estimate's real tip is nearer the target than the last one's.
        before = next(x for x in reversed(trace[:i]) if x["kind"] == "estimate")
        after = next(x for x in trace[i + 1:] if x["kind"] == "estimate")
        assert after["true_ahead_mm"] < before["true_ahead_mm"] - 2.0
    # Any retraction comes after the deferrals, on the deeper needle.
    retractions = [i for i, t in enumerate(trace) if t["kind"] == "correction" and t["action"] == "retract"]
    assert all(i > deferred[-1] for i in retractions)
    if rep["reached_target"]:
        assert rep["truth_tip_in_lesion"], rep
    else:
        assert rep["outcome"].startswith("aborted: ") and rep["robot_state_at_end"] in ("STOP", "EMERGENCY")
