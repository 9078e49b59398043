"""The final approach, headless over the real links: each decision is logged, a still needle whose tips lie
beside the target but whose line passes within its tolerance steps on instead of stalling, confirmed tips on
both sides of the target bracket the depth still to go, and at the end of the insertion's travel a tip within
the tolerance is taken as reached."""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import pytest

from console.bench.procedure_runs import run_trial
from console.scenario import FaultSpec, LesionSpec, Scenario
from console.worker import read_log
from console.worker.procedure import ProcedureConfig
from robot_link.kinematics import SerialNeedleRobot

pytestmark = [pytest.mark.timeout(400), pytest.mark.slow]

TOL = 0.3
DECISIONS = {"look again", "step", "step beside", "reached", "pull back"}


def _fast(seed: int, **kw: Any) -> Scenario:
    return Scenario(seed=seed, step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, volume_duration_s=1.0,
                    max_time_s=300.0, **kw)


def _insertion_after(records: list[dict[str, Any]], i: int) -> tuple[int, int]:
    """The insertion joint's count before record ``i`` and once the motion that follows it has ended."""
    before = [r["q_steps"][-1] for r in records[:i] if r["event"] == "JointState"][-1]
    after = next(r["q_steps"][-1] for r in records[i:] if r["event"] == "JointState" and not r["moving"])
    return before, after


def _check_end(rep: dict[str, Any], records: list[dict[str, Any]]) -> None:
    """A decided end: reached with the real tip in the lesion, or stopped safely with the reason."""
    if rep["reached_target"]:
        assert rep["truth_tip_in_lesion"], rep
    else:
        assert rep["outcome"].startswith("aborted: ") and rep["robot_state_at_end"] in ("STOP", "EMERGENCY"), rep
    assert records[-1]["event"] == "ProcedureEnded" and records[-1]["outcome"] == rep["outcome"]


def test_tips_beside_the_target_with_the_line_within_tolerance_step_on_and_end_decided(tmp_path):
    """A target tolerance of 0.3 mm, about what the estimates resolve, and a line tolerance widened by at least
    4° of axis uncertainty over the distance to go: the still tips often lie a little beside the target while
    the line of the still needle passes within its tolerance. Before, the needle held
    still there until the looks ran out, short of the target (hit-rate sphere seed 45 stopped 6.3 mm short).
    Now, its line judged on the still needle alone, it steps on by the depth still to go (at most one insertion
    step), towards the target, where the tips' lateral miss decides: reached, or the plan retracts. Whatever the
    end, it is a decided one. (A run whose tips happen to fall within 0.3 mm, or whose line misses, never needs the
    step: the next seed is tried, at most three.)"""
    cfg = ProcedureConfig()
    step_mm = SerialNeedleRobot.from_file().joints[-1].step
    seen = []
    for seed in range(3):
        log = tmp_path / f"proc{seed}.jsonl"
        rep = run_trial(_fast(seed, target_tolerance_mm=TOL), log_path=log,
                        procedure_overrides={"axis_sigma_deg": 4.0}).report
        records = read_log(log)
        _check_end(rep, records)
        final = [(i, r) for i, r in enumerate(records) if r["event"] == "FinalApproach"]
        assert {r["decision"] for _, r in final} <= DECISIONS
        seen.append([(r["decision"], r["reason"]) for _, r in final])
        beside = [(i, r) for i, r in final if r["decision"] == "step beside"]
        for i, r in beside:
            # Confirmed short of the target and beside it: the record says by how much, the step is what is
            # left to go (at most one insertion step), and the needle moved forward by it.
            assert r["lateral_mm"] > TOL and r["to_go_mm"] > cfg.depth_tolerance_mm, r
            # Taken on the needle held still since its last motion: at least the estimates a confirmation needs,
            # and nothing but looks decided since then.
            still_since = max(k for k in range(i) if records[k]["event"] == "JointState")
            assert sum(1 for k in range(still_since, i) if records[k]["event"] == "NeedleEstimate") \
                >= cfg.min_estimates_to_reach
            assert all(p["decision"] == "look again" for k, p in final if still_since < k < i)
            before, after = _insertion_after(records, i)
            want = min(cfg.insert_step_mm, r["to_go_mm"])
            assert abs((after - before) * step_mm - want) <= step_mm, (before, after, want)
        if beside:
            return
    pytest.fail(f"no step beside the target in three runs: {seen}")


def test_confirmed_tips_on_both_sides_of_the_target_bracket_the_depth_to_go(tmp_path):
    """A depth tolerance of 0.1 mm makes the approach step and pull back across the target. Once confirmed
    positions lie on both sides of it, the depth still to go comes from all of them through the odometer
    (``bracket_final_approach``), and the decision says so. A claimed success is a real one. (A run whose first
    confirmed tip happens to fall within 0.1 mm never crosses the target: the next seed is tried, at most
    five. With the 0.25 mm insertion step that is common: in one CI run of 2026-12-22 seeds 0-2 all reached
    within 0.10 mm without crossing.)"""
    seen = []
    for seed in range(5):
        log = tmp_path / f"proc{seed}.jsonl"
        rep = run_trial(_fast(seed), log_path=log, procedure_overrides={"depth_tolerance_mm": 0.1}).report
        records = read_log(log)
        _check_end(rep, records)
        final = [r for r in records if r["event"] == "FinalApproach"]
        assert {r["decision"] for r in final} <= DECISIONS
        seen.append([(r["decision"], r["reason"]) for r in final])
        confirmed = [r for r in final if r["decision"] in ("step", "reached", "pull back")]
        bracketed = [r for r in confirmed if "on both sides of the target" in r["reason"]]
        if not bracketed:
            continue
        # A bracket needs positions confirmed more than the depth tolerance short of and beyond the target: among
        # those confirmed before it (each record's own depth to go) and its own position ("here").
        first = bracketed[0]
        here = re.search(r"\(here ([+-][0-9.]+) mm\)", first["reason"])
        assert here, first["reason"]
        depths = [r["to_go_mm"] for r in confirmed if r["seq"] < first["seq"]] + [float(here.group(1))]
        assert min(depths) < -0.1 and max(depths) > 0.1, depths
        return
    pytest.fail(f"no bracketed decision in five runs: {seen}")


def _at_travel_end(tmp_path: Any, lost_steps: int, *, after_update: int | None = None, real_short: int | None = None,
                   reref: bool = False) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """A box lesion (23 × 14 × 7 mm) whose centre is planned at the full 100 mm of the insertion (no reserve
    kept), and the insertion's steppers losing ``lost_steps`` steps: after the alignment (by the initial insertion,
    before any image of the needle), or after ``after_update`` estimates (while it is tracked). By the controller's
    counts the needle reaches the end of its travel that many steps short of the target; at the end the real joint
    is ``real_short`` (default ``lost_steps``) steps short of the counts' limit. ``reref``: with the insertion
    re-reference at the travel end (off, the reach rule alone: its estimate of the steps lost since the first image
    carries two positions' tip errors along the needle, 0.5–1.0 mm seen with none lost, and may give some back)."""
    when: dict[str, Any] = {"after_state": "aligned"} if after_update is None else {"after_update": after_update}
    sc = Scenario(seed=5, lesion=LesionSpec(kind="box", center_patient_mm=(20.2, -18.7, 1.0)), target_tolerance_mm=3.0,
                  step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, volume_duration_s=1.0, max_time_s=300.0,
                  faults=(FaultSpec("skip", params={"joint": "insertion", "steps": lost_steps}, **when),))
    log = tmp_path / f"proc{lost_steps}.jsonl"
    # The re-reference's cap at the 8 steps it had until the twentieth session (its default is 16), so that where the
    # needle ends does not depend on the image's estimate of the 16 lost.
    rep = run_trial(sc, log_path=log, procedure_overrides={"insertion_reserve_mm": 0.0, "insertion_reref_max_steps": 8,
                                                           "reref_insertion_at_travel_end": reref}).report
    records = read_log(log)
    _check_end(rep, records)
    robot = SerialNeedleRobot.from_file()
    assert rep["truth_q_believed_steps"][-1] == int(robot.max_steps[-1]), rep  # at the end of the travel
    short = lost_steps if real_short is None else real_short
    assert rep["truth_q_real_steps"][-1] == int(robot.max_steps[-1]) - short, rep
    return rep, records


def test_at_the_end_of_the_insertion_travel_a_tip_within_tolerance_is_reached(tmp_path):
    """2 mm short at the end of the travel (by more than the depth tolerance), within the 3 mm tolerance of the
    target in 3D: reached there (``reach_at_travel_end``), the real tip in the lesion; it ended as out of travel
    before."""
    rep, records = _at_travel_end(tmp_path, 8)
    assert rep["reached_target"] and rep["truth_tip_in_lesion"], rep
    (last,) = [r for r in records if r["event"] == "FinalApproach"][-1:]
    assert last["decision"] == "reached" and "end of the insertion's travel" in last["reason"], last
    assert 0.75 < last["to_go_mm"] and float(np.hypot(last["to_go_mm"], last["lateral_mm"])) <= 3.0, last


def test_at_the_end_of_the_insertion_travel_a_tip_beyond_tolerance_ends_safely(tmp_path):
    """4 mm short at the end of the travel, beyond the 3 mm tolerance: not reached; the procedure ends safely,
    saying by how much the target lies beyond the travel."""
    rep, _ = _at_travel_end(tmp_path, 16)
    assert not rep["reached_target"] and rep["n_insertion_rerefs"] == 0, rep
    assert "beyond the insertion's travel" in rep["outcome"], rep


def test_insertion_steps_lost_while_tracked_are_re_referenced_at_the_end_of_the_travel(tmp_path):
    """16 insertion steps (4 mm) lost after the needle was first imaged: at the end of the travel by the counts the
    image shows the needle advanced less than commanded; the insertion is re-referenced by at most 8 steps
    (``insertion_reref_max_steps`` as set here) and the needle goes 2 mm further, within the 3 mm tolerance:
    reached, the real tip in the lesion."""
    rep, records = _at_travel_end(tmp_path, 16, after_update=4, real_short=8, reref=True)
    assert rep["reached_target"] and rep["truth_tip_in_lesion"], rep
    rerefs = [r for r in records if r["event"] == "CorrectionApplied"
              and "insertion re-referenced at the end of its travel" in r["detail"].get("reason", "")]
    assert len(rerefs) == 1 and rep["n_insertion_rerefs"] == 1, (rerefs, rep)
    (rr,) = rerefs
    assert rr["q_offset_steps"][-1] == -8 and rr["q_offset_steps"][:-1] == [0] * 5, rr
    shown = float(re.search(r"advanced ([0-9.]+) mm less", rr["detail"]["reason"]).group(1))
    assert 2.5 < shown < 6.0, rr  # the 4 mm lost, as the image sees it (two positions' tip errors along the needle)
    # It came at the end of the travel by the counts, and the needle moved on after it.
    i = records.index(rr)
    before, after = _insertion_after(records, i)
    robot = SerialNeedleRobot.from_file()
    assert before == int(robot.max_steps[-1]) and after == int(robot.max_steps[-1]), (before, after)
    moved = [r for r in records[i:] if r["event"] == "JointState" and r["moving"]]
    assert moved, "no motion after the re-reference"
