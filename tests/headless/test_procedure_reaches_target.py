"""The whole biopsy, headless, over the real links, reaches the target with skipped steps injected."""

from __future__ import annotations

import pytest

from console.bench.procedure_runs import run_trial
from console.scenario import FaultSpec, Scenario
from console.worker import read_log
from console.worker.procedure import ProcedureConfig

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]


def test_closed_loop_acts_on_the_images_and_ends_inside_the_lesion_or_safely(tmp_path):
    """One tooth pitch (4 steps, 2°) of the pitch rack is lost while aligning. The closed loop must see it in
    the images and correct (REREF_, and retract + re-orient when the predicted miss is too large). With the
    shipped segmenter it reaches the lesion in most runs, not all (docs/benchmarks.md, hit-rate); so this test
    pins what must hold every time: a claimed success is a real one (the simulator's true tip is inside the
    lesion), and anything else ends safely with the robot stopped and the reason logged."""
    sc = Scenario(seed=0, step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, volume_duration_s=1.0,
                  faults=(FaultSpec("skip", after_state="planned", params={"joint": "pitch", "steps": 4}),),
                  max_time_s=200.0)
    log = tmp_path / "proc.jsonl"
    rep = run_trial(sc, log_path=log, procedure_overrides={"max_retractions": 10}, trace=True).report
    records = read_log(log)
    # The bench's trace (console/bench/trial_trace.py): one record per estimate, in order, read against the
    # simulator's real needle in the same patient frame (a frame error would put the tips centimetres off).
    trace = [t for t in rep["trace"] if t["kind"] == "estimate"]
    logged = [r for r in records if r["event"] == "NeedleEstimate"]
    assert [t["tip_source"] for t in trace] == [r["tip_source"] for r in logged] and trace
    errs = sorted(t["tip_err_mm"] for t in trace)
    assert errs[len(errs) // 2] < 2.0
    assert all(abs(t["tip_along_mm"]) <= t["tip_err_mm"] + 0.011 for t in trace)
    assert abs(trace[0]["lost_steps"][4]) >= 4  # the pitch's lost tooth pitch, not yet re-referenced
    assert rep["trace"][-1]["kind"] == "state"
    assert rep["n_updates"] >= 1 and any(r["event"] == "CorrectionApplied" for r in records)
    assert records[-1]["event"] == "ProcedureEnded" and records[-1]["outcome"] == rep["outcome"]
    # Every move of the tip cross-section toward the entry is reported as it happens and counted in the report.
    retreats = [r for r in records if r["event"] == "Fault" and "shallower than predicted" in r["reason"]]
    assert rep["n_tip_retreats"] == len(retreats)
    advances = [r for r in records if r["event"] == "Fault" and "entry cross-section moves to" in r["reason"]]
    assert rep["n_entry_advances"] == len(advances)
    refused = [r for r in records if r["event"] == "Fault" and "not the needle's shaft" in r["reason"]]
    assert rep["n_tip_sections_refused"] == len(refused)
    # Every retraction held for the axis's re-estimate is logged as a hold saying so, and counted.
    waits = [r for r in records if r["event"] == "CorrectionApplied" and r["action"] == "hold"
             and str(r.get("detail", {}).get("reason", "")).startswith("retraction waits for the next update")]
    assert rep["n_retraction_waits"] == len(waits)
    # Every estimate whose tip the tracker put at the odometer's depth is counted.
    kinematic = [r for r in records if r["event"] == "NeedleEstimate" and r["tip_source"] == "kinematics"]
    assert rep["n_kinematic_tips"] == len(kinematic)
    # With the shipped segmenter the tracker places the tips with the learned tip refiner.
    sources = {r["tip_offset_source"] for r in records if r["event"] == "NeedleEstimate"}
    assert "refiner" in sources and sources <= {"refiner", "table"}
    # A tip offset from the table means the tip refiner could not read that slice: each such failure is reported
    # (the count also holds slices whose estimate was not published). The centre refiner's count is carried
    # too; what it counts is tested in tests/tracking (a refiner made to fail).
    table = sum(1 for r in records if r["event"] == "NeedleEstimate" and r["tip_offset_source"] == "table")
    assert rep["n_tip_refiner_failures"] >= table
    assert isinstance(rep["n_centre_refiner_failures"], int)
    # No steering on an estimate seen in a plane planned from the kinematics alone (after a guide move, before the
    # cross-sections' axis): the correction after each of the first max_prior_plane_holds in a row is a hold.
    # Nor on another interim estimate (a full update under way, its cross-sections still to come): the first
    # max_interim_holds in a row are holds too (the worker's count also restarts after each motion, so it is
    # never above the one counted here).
    cap, cap_interim = ProcedureConfig().max_prior_plane_holds, ProcedureConfig().max_interim_holds
    run = run_interim = 0
    for i, r in enumerate(records):
        if r["event"] != "NeedleEstimate":
            continue
        run = run + 1 if r["plane_from_prior"] else 0
        run_interim = run_interim + 1 if r["interim"] and not r["plane_from_prior"] else 0
        after = next(x for x in records[i + 1:] if x["event"] in ("CorrectionApplied", "ProcedureEnded"))
        if 0 < run <= cap or 0 < run_interim <= cap_interim:
            assert after["event"] == "ProcedureEnded" or after["action"] == "hold", (r, after)
        elif r["plane_from_prior"]:
            # Past the cap: at most an insertion step, never a re-orientation or a re-reference on it.
            assert after["event"] == "ProcedureEnded" or after["action"] in ("hold", "continue"), (r, after)
            assert after["event"] == "ProcedureEnded" or after["q_offset_steps"] == [], (r, after)
    if rep["reached_target"]:
        assert rep["truth_tip_in_lesion"], rep
        assert rep["final_tip_error_mm"] < 5.0, rep
    else:
        assert rep["outcome"].startswith("aborted: ") and len(rep["outcome"]) > len("aborted: ")
        assert rep["robot_state_at_end"] in ("STOP", "EMERGENCY")


def test_open_loop_reports_what_kinematics_alone_did(tmp_path):
    sc = Scenario(seed=0, step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, volume_duration_s=1.0,
                  closed_loop=False, faults=(FaultSpec("skip", after_state="planned",
                                                       params={"joint": "pitch", "steps": 8}),))
    rep = run_trial(sc).report
    assert rep["reached_target"] and rep["outcome"] == "reached"  # "reached" the planned depth
    assert rep["n_corrections"] == 0
    q_real, q_bel = rep["truth_q_real_steps"], rep["truth_q_believed_steps"]
    assert q_bel[4] - q_real[4] >= 8, "the lost steps stay lost without image feedback"
