"""A needle the loop cannot use is advanced along its own line while shallow, never re-oriented, and the
procedure still ends safely when no usable estimate comes."""

from __future__ import annotations

import pytest

from console.bench.procedure_runs import run_trial
from console.scenario import Scenario
from console.worker import read_log
from console.worker.procedure import ProcedureConfig
from robot_link.correction import CorrectionPolicy
from tracker_core.tracking import TrackerConfig

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]

SEEN = "so that it can be seen"
#: No estimate at all: every cross-section axis refused (0.01° from the prediction allowed), every refined mask too.
UNSEEN = TrackerConfig(max_axis_disagreement_deg=0.01, min_confidence=1.01)


def test_holds_on_a_shallow_needle_advance_it_along_its_line_then_end_safely(tmp_path):
    """No estimate is good enough (the correction demands confidence 0.99), so every one is a hold. After
    every ``holds_before_advance`` holds the needle, still shallow and far from the target, gets one insertion
    step along its line, while it is less than ``advance_to_be_seen_max_mm`` in tissue; at
    ``max_consecutive_holds`` the procedure ends safely. The guide never moves and nothing is retracted."""
    cfg = ProcedureConfig()
    sc = Scenario(seed=0, step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, volume_duration_s=1.0,
                  max_time_s=200.0)
    log = tmp_path / "proc.jsonl"
    rep = run_trial(sc, log_path=log, procedure_overrides={"correction": CorrectionPolicy(min_confidence=0.99)}
                    ).report
    records = read_log(log)
    corrections = [r for r in records if r["event"] == "CorrectionApplied"]
    advances = [i for i, r in enumerate(corrections) if SEEN in r["detail"]["reason"]]
    # 10 mm past the skin after the initial insertion, 5 mm a step: advanced at the 4th and 8th hold (15, 20 mm),
    # and the 12th hold ends the procedure.
    assert len(advances) == 2, [r["detail"]["reason"] for r in corrections]
    holds_before = [sum(1 for r in corrections[:i] if r["action"] == "hold") for i in advances]
    assert holds_before == [cfg.holds_before_advance, 2 * cfg.holds_before_advance]
    assert all(corrections[i]["action"] == "continue" and corrections[i]["q_offset_steps"] == [] for i in advances)
    assert all(r["action"] == "hold" for i, r in enumerate(corrections) if i not in advances)
    assert rep["outcome"].startswith(f"aborted: {cfg.max_consecutive_holds} consecutive updates unusable"), rep
    assert rep["n_retractions"] == 0 and rep["robot_state_at_end"] in ("STOP", "EMERGENCY")
    # The guide joints stay where the alignment put them; only the insertion joint moves, and forward.
    t0 = next(i for i, r in enumerate(records) if r["event"] == "StateChanged" and r["new"].lower() == "tracking")
    joints = [r["q_steps"] for r in records[t0:] if r["event"] == "JointState"]
    assert joints and all(q[:-1] == joints[0][:-1] for q in joints)
    assert joints[-1][-1] > joints[0][-1]


def test_misses_on_a_shallow_needle_advance_it_along_its_line_then_end_safely(tmp_path):
    """Every axis from the cross-sections is refused (the tracker allows 0.01° from the prediction) and every
    refined mask too (it demands confidence 1.01), so no update yields an estimate and every slice is a miss.
    After every ``misses_before_advance`` misses in a row the
    needle, still shallow and far from the target, gets one insertion step along its line; at
    ``max_consecutive_misses`` the procedure ends safely. The guide never moves and nothing is retracted.
    Without the advance on misses the needle stays at the initial 10 mm (hit-rate sphere 200026)."""
    cfg = ProcedureConfig()
    sc = Scenario(seed=0, step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, volume_duration_s=1.0,
                  max_time_s=200.0)
    log = tmp_path / "proc.jsonl"
    rep = run_trial(sc, log_path=log,
                    procedure_overrides={"tracker": UNSEEN}).report
    records = read_log(log)
    corrections = [r for r in records if r["event"] == "CorrectionApplied"]
    advances = [r for r in corrections if SEEN in r["detail"]["reason"]]
    assert advances and all("slices in a row without the needle" in r["detail"]["reason"] for r in advances), \
        [r["detail"]["reason"] for r in corrections]
    assert all(r["action"] == "continue" and r["q_offset_steps"] == [] for r in advances)
    # 10 mm past the skin after the initial insertion: advanced after the 6th and the 12th miss in a row (to 15
    # and 20 mm), and the 15th ends the procedure.
    counts = [int(r["detail"]["reason"].split(" slices")[0]) for r in advances]
    assert counts == [cfg.misses_before_advance, 2 * cfg.misses_before_advance], counts
    assert rep["outcome"].startswith(f"aborted: needle not found in {cfg.max_consecutive_misses} consecutive"), rep
    assert rep["n_retractions"] == 0 and rep["robot_state_at_end"] in ("STOP", "EMERGENCY")
    t0 = next(i for i, r in enumerate(records) if r["event"] == "StateChanged" and r["new"].lower() == "tracking")
    joints = [r["q_steps"] for r in records[t0:] if r["event"] == "JointState"]
    assert joints and all(q[:-1] == joints[0][:-1] for q in joints)
    assert joints[-1][-1] > joints[0][-1]  # inserted beyond the initial 10 mm: the advance moved the needle


def test_no_advance_on_misses_when_switched_off(tmp_path):
    """``misses_before_advance=0``: the same misses leave the needle where the initial insertion put it."""
    sc = Scenario(seed=0, step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, volume_duration_s=1.0,
                  max_time_s=200.0)
    log = tmp_path / "proc.jsonl"
    rep = run_trial(sc, log_path=log, procedure_overrides={
        "tracker": UNSEEN, "misses_before_advance": 0}).report
    records = read_log(log)
    assert not [r for r in records if r["event"] == "CorrectionApplied" and SEEN in r["detail"]["reason"]]
    assert rep["outcome"].startswith("aborted: needle not found"), rep
    t0 = next(i for i, r in enumerate(records) if r["event"] == "StateChanged" and r["new"].lower() == "tracking")
    at_start = [r["q_steps"] for r in records[:t0] if r["event"] == "JointState"][-1]  # after the 10 mm insertion
    assert all(r["q_steps"] == at_start for r in records[t0:] if r["event"] == "JointState")
    # The controller's own counts at the end (not only the joint states logged, of which there may be none once
    # tracking starts): no joint moved after the initial insertion.
    assert rep["truth_q_believed_steps"] == at_start, (rep["truth_q_believed_steps"], at_start)
