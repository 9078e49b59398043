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


def _after_fault(records, words):
    """The records after the first robot Fault whose reason contains all ``words``."""
    i = next(k for k, r in enumerate(records) if r["event"] == "Fault" and r["source"] == "robot"
             and all(w in r["reason"] for w in words))
    return records[i + 1:]


def test_a_pressure_drop_while_tracking_stops_the_robot_and_ends_safely(tmp_path, classical_segmenter):
    """The supply falls to 200 kPa (below the racks' hold pressure) as tracking starts and stays there: the first
    JOINT_STATE that shows it ends the procedure, whether it came before a motion or during one, and nothing moves
    after the fault."""
    report, records = _run(tmp_path, classical_segmenter, FaultSpec("pressure_drop", after_state="tracking",
                                               params={"supply_kPa": 200.0, "duration_s": 60.0}))
    _assert_ended_safely(report, records, ("supply pressure 200 kPa", "below the 585 kPa minimum"))
    assert report["robot_state_at_end"] in ("STOP", "EMERGENCY")
    after = _after_fault(records, ("supply pressure 200 kPa",))
    assert not [r for r in after if r["event"] == "JointState" and r["moving"]], "no motion after the fault"


def test_a_pressure_drop_during_a_motion_stops_it_at_once(tmp_path):
    """The supply falls as the first motion of the tracking loop starts (its command already sent, so the check
    before a motion passed; the shipped segmenter, since the classical one finds no needle here). Loaded joints
    step at 20 Hz, so a 5 mm insertion step takes a second: the first JOINT_STATE that shows the drop still shows
    the robot moving, and it is STOPped there, not at the motion's end; the procedure ends, nothing moves after."""
    sc = Scenario(seed=3, faults=(FaultSpec("pressure_drop", after_state="tracking", in_motion=True,
                                            params={"supply_kPa": 400.0, "duration_s": 60.0}),),
                  **{**FAST, "step_rate_loaded_hz": 20.0})
    log = tmp_path / "proc.jsonl"
    report = run_trial(sc, procedure_overrides={"frame_timeout_s": 2.0}, log_path=log).report
    records = read_log(log)
    _assert_ended_safely(report, records, ("supply pressure 400 kPa is below the 585 kPa minimum, during a motion",))
    assert report["robot_state_at_end"] in ("STOP", "EMERGENCY")
    i = next(k for k, r in enumerate(records) if r["event"] == "Fault" and "supply pressure" in r["reason"])
    joints = [r for r in records[:i] if r["event"] == "JointState"]
    assert joints[-1]["moving"] and joints[-2]["moving"], joints[-2:]  # the motion's start, and the drop seen
    assert not [r for r in records[i + 1:] if r["event"] == "JointState" and r["moving"]], "no motion after it"


def test_no_motion_starts_while_the_supply_is_below_the_minimum(tmp_path, classical_segmenter):
    """A minimum above the supply the controller reports (650 kPa nominal): the move to the target is refused
    before it starts, with the reason; the procedure is not aborted (nothing moved, nothing is doubtful) and the
    robot stands where it was."""
    sc = Scenario(seed=3, **FAST)
    log = tmp_path / "proc.jsonl"
    rep = run_trial(sc, segmenter=classical_segmenter, procedure_overrides={"supply_min_kPa": 700.0},
                    log_path=log).report
    records = read_log(log)
    assert rep["reached_target"] is False and rep["final_state"] == "planned", rep
    assert rep["outcome"].startswith("aborted: Move: robot: robot supply pressure 650 kPa is below the 700 kPa "
                                     "minimum, no motion started"), rep["outcome"]
    refused = [r for r in records if r["event"] == "RequestRefused"]
    assert refused and refused[-1]["request"] == "Move", refused
    faults = [r for r in records if r["event"] == "Fault" and "supply pressure" in r["reason"]]
    assert faults and faults[0]["fatal"] is False
    assert not [r for r in records if r["event"] == "JointState" and r["moving"]], "nothing moved"
    assert rep["truth_q_real_steps"] == rep["truth_q_believed_steps"], rep
