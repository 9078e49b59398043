"""A re-orientation that lost steps is done again in place, before any insertion, when the corrected line misses the
target by more than its tolerance (ProcedureConfig.redo_lossy_reorientation), headless over the real links."""

from __future__ import annotations

from typing import Any

import pytest

from console.bench.procedure_runs import run_trial
from console.scenario import FaultSpec, Scenario
from console.worker.procedure import ProcedureConfig

pytestmark = [pytest.mark.timeout(600), pytest.mark.slow]

TOL = 1.5
REDO = "re-orient again in place"


def _run(seed: int, **overrides: Any) -> dict[str, Any]:
    """Twelve pitch steps lost while aligning (the line misses, and the loop retracts and re-orients once the needle
    is deep enough), then two more lost by the next pitch motion, the re-orientation: its line still misses, by
    less than the tolerance widened by the axis uncertainty over the depth to go but more than the tolerance. The
    deferral of a retraction on a shallow needle (``min_retract_depth_mm``; tests/headless/test_deferred_retraction.py)
    is off: where the loop's timing left the needle under 38 mm when the redo was due, it had turned the redo into an
    insertion step (a CI run under load), so the redo would not be seen on the needle the re-orientation left."""
    overrides = {"min_retract_depth_mm": 0.0, **overrides}
    sc = Scenario(seed=seed, step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, volume_duration_s=1.0,
                  target_tolerance_mm=TOL, max_time_s=200.0,
                  faults=(FaultSpec("skip", after_state="planned", params={"joint": "pitch", "steps": 12}),
                          FaultSpec("skip", after_state="tracking", params={"joint": "pitch", "steps": 2})))
    return run_trial(sc, trace=True, procedure_overrides=overrides).report


def _after_first_reorientation(trace: list[dict[str, Any]]) -> tuple[int, list[dict[str, Any]]]:
    """Index of the first acted retraction (a paper-rule one) and the correction records that follow it."""
    first = next(i for i, t in enumerate(trace) if t["kind"] == "correction" and t["action"] == "retract"
                 and t["reason"].startswith("predicted miss"))
    return first, [t for t in trace[first + 1:] if t["kind"] == "correction" and t["action"] != "hold"]


def _check_end(rep: dict[str, Any]) -> None:
    if rep["reached_target"]:
        assert rep["truth_tip_in_lesion"], rep
    else:
        assert rep["outcome"].startswith("aborted: ") and rep["robot_state_at_end"] in ("STOP", "EMERGENCY"), rep


def test_the_redo_is_on_by_default():
    assert ProcedureConfig().redo_lossy_reorientation


def test_a_reorientation_that_lost_steps_is_redone_in_place_before_any_insertion():
    seen = []
    for seed in (0, 1, 2):
        rep = _run(seed)
        _check_end(rep)
        trace = rep["trace"]
        first, after = _after_first_reorientation(trace)
        seen.append([(t["action"], t["reason"][:90]) for t in after[:3]])
        # The decisions right after the first re-orientation, up to the first that is not a redo: the redo acts on
        # the last of its run (the ones before are held for the estimates it needs).
        redo = []
        for i in range(first + 1, len(trace)):
            t = trace[i]
            if t["kind"] != "correction" or t["action"] == "hold":
                continue
            if REDO not in t["reason"] or t["reason"].startswith("retraction deferred"):
                break
            redo.append(i)
        if not redo:
            continue
        # Decided on the needle as the re-orientation left it: no insertion between the two (the real tip's depth
        # to go is the same in every estimate since), and no other decision acted on before the redo.
        last = redo[-1]
        between = [t for t in trace[first + 1:last] if t["kind"] == "estimate"]
        assert between and max(t["true_ahead_mm"] for t in between) - min(t["true_ahead_mm"] for t in between) < 0.3
        # It says which joints lost steps and by how much the corrected line misses (more than the tolerance).
        reason = trace[last]["reason"]
        assert "lost steps (" in reason and "pitch" in reason, reason
        assert trace[last]["predicted_miss_mm"] > TOL
        # The guide moved back to where the re-orientation meant it to go: the real line misses by less afterwards.
        before = between[-1]["true_miss_mm"]
        nxt = next(t for t in trace[last + 1:] if t["kind"] == "estimate")
        assert nxt["true_miss_mm"] < before - 0.3, (before, nxt)
        # In place: not retracted again (that would leave the tip 10 mm further from the target; the guide move
        # itself shifts the real depth to go by a fraction of a millimetre).
        assert abs(nxt["true_ahead_mm"] - between[-1]["true_ahead_mm"]) < 3.0
        assert rep["n_reorients_redone"] >= 1, rep  # counted in the report
        assert rep["n_reorients_redone"] <= rep["n_retractions"], rep  # at most once per retraction
        return
    pytest.fail(f"no re-orientation redone in three runs: {seen}")


def test_switched_off_the_needle_is_inserted_along_the_line_the_reorientation_left():
    seen = []
    for seed in (0, 1, 2):
        rep = _run(seed, redo_lossy_reorientation=False)
        _check_end(rep)
        trace = rep["trace"]
        assert not [t for t in trace if t["kind"] == "correction" and REDO in t["reason"]]
        assert rep["n_reorients_redone"] == 0, rep
        first, after = _after_first_reorientation(trace)
        seen.append([(t["action"], t["predicted_miss_mm"]) for t in after[:2]])
        # The case the redo takes: the first decision acted on after the re-orientation continues on a line that
        # misses by more than the tolerance (within its widened tolerance); switched off, the needle is inserted.
        if not after or after[0]["action"] not in ("continue", "reref") or after[0]["predicted_miss_mm"] <= TOL:
            continue
        est = [t for t in trace[first + 1:] if t["kind"] == "estimate"]
        assert min(t["true_ahead_mm"] for t in est) < est[0]["true_ahead_mm"] - 2.0
        return
    pytest.fail(f"no run continued on a line missing by more than {TOL} mm after the re-orientation: {seen}")
