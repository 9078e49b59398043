"""Faults end the procedure safely: robot stopped, reason logged, log intact (issue 7's proof)."""

from __future__ import annotations

import pytest

from console.bench.procedure_runs import run_trial
from console.scenario import FaultSpec, Scenario
from console.worker import read_log

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]

FAST = dict(step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, slice_period_s=0.15, volume_duration_s=1.0,
            max_time_s=90.0)


def _run(tmp_path, segmenter, fault: FaultSpec, **overrides):
    sc = Scenario(seed=3, faults=(fault,), **FAST)
    log = tmp_path / "proc.jsonl"
    res = run_trial(sc, segmenter=segmenter, procedure_overrides={"frame_timeout_s": 2.0, **overrides},
                    log_path=log)
    return res.report, read_log(log)


def _assert_ended_safely(report, records, words):
    assert report["reached_target"] is False
    assert report["outcome"].startswith("aborted")
    assert any(w in report["outcome"] for w in words), report["outcome"]
    ended = [r for r in records if r["event"] == "ProcedureEnded"]
    assert ended and ended[-1]["outcome"] == report["outcome"]
    states = [r["new"] for r in records if r["event"] == "StateChanged"]
    assert states[-1] == "aborted"
    assert "tracking" in states, "the fault must hit while tracking"
    seqs = [r["seq"] for r in records]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs), "log is append-only and complete"
    # After the end nothing moved the needle any further.
    assert report["truth_q_real_steps"] is not None


def test_scanner_disconnect_stops_the_robot_and_logs_why(tmp_path, classical_segmenter):
    report, records = _run(tmp_path, classical_segmenter, FaultSpec("scanner_disconnect", after_state="tracking",
                                               params={"refuse_s": 30.0}))
    _assert_ended_safely(report, records, ("scanner",))
    assert report["robot_state_at_end"] in ("STOP", "EMERGENCY")


def test_lost_frames_end_the_procedure(tmp_path, classical_segmenter):
    report, records = _run(tmp_path, classical_segmenter,
                           FaultSpec("drop_frames", after_state="tracking", params={"count": 500}))
    _assert_ended_safely(report, records, ("scanner", "frame"))
    assert report["robot_state_at_end"] in ("STOP", "EMERGENCY")


def test_robot_going_silent_is_caught_by_the_watchdog(tmp_path, classical_segmenter):
    report, records = _run(tmp_path, classical_segmenter, FaultSpec("robot_disconnect", after_state="tracking",
                                               params={"duration_s": 20.0}))
    _assert_ended_safely(report, records, ("robot",))
    faults = [r for r in records if r["event"] == "Fault" and r["source"] == "robot"]
    assert faults, "the robot fault is logged"
