"""The insertion re-reference at the end of the travel counts the steps lost at the guide's earlier poses too
(ProcedureConfig.insertion_reref_across_guide_moves), headless over the real links: the insertion loses 36 steps
(9 mm) while tracked before the loop re-orients, and the counts end the travel short of the target."""

from __future__ import annotations

import re
from typing import Any

import pytest

from console.bench.procedure_runs import run_trial
from console.scenario import FaultSpec, LesionSpec, Scenario
from console.worker import read_log

pytestmark = [pytest.mark.timeout(400), pytest.mark.slow]

REREF = "insertion re-referenced at the end of its travel"


def _run(tmp_path: Any, across: bool) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """A box lesion whose centre is planned at the full 100 mm of the insertion (no reserve kept, 3 mm tolerance).
    Twelve pitch steps lost while aligning make the line miss, so the loop retracts and re-orients once the needle
    is deep enough; before that, after the 2nd, 4th and 6th estimates, the insertion's next 12 steps are lost each
    time. By the counts the travel then ends 3-5 mm short of the target (its depth along the re-oriented line
    differs from the plan's), beyond the 3 mm tolerance and within it once the re-reference gives back its 8 steps
    (2 mm, the procedure's cap); the steps lost since the guide last moved are far fewer than its 1 mm minimum."""
    sc = Scenario(seed=5, lesion=LesionSpec(kind="box", center_patient_mm=(20.2, -18.7, 1.0)), target_tolerance_mm=3.0,
                  step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, volume_duration_s=1.0, max_time_s=300.0,
                  faults=(FaultSpec("skip", after_state="planned", params={"joint": "pitch", "steps": 12}),
                          *(FaultSpec("skip", after_update=u, params={"joint": "insertion", "steps": 12})
                            for u in (2, 4, 6))))
    log = tmp_path / f"across{int(across)}.jsonl"
    rep = run_trial(sc, log_path=log, procedure_overrides={
        "insertion_reserve_mm": 0.0, "insertion_reref_across_guide_moves": across}).report
    records = read_log(log)
    assert records[-1]["event"] == "ProcedureEnded" and records[-1]["outcome"] == rep["outcome"]
    assert rep["n_retractions"] >= 1, rep  # the guide moved after the insertion lost its steps
    return rep, records


def test_steps_lost_before_a_reorientation_are_re_referenced_at_the_end_of_the_travel(tmp_path):
    rep, records = _run(tmp_path, across=True)
    assert rep["reached_target"] and rep["truth_tip_in_lesion"], rep
    rerefs = [r for r in records if r["event"] == "CorrectionApplied" and REREF in r["detail"].get("reason", "")]
    assert len(rerefs) == 1 and rep["n_insertion_rerefs"] == 1, (rerefs, rep)
    (rr,) = rerefs
    assert rr["q_offset_steps"] == [0] * 5 + [-8] and rr["detail"]["limited"], rr  # the procedure's 8 steps
    reason = rr["detail"]["reason"]
    poses = re.search(r"over the guide's last (\d+) poses", reason)
    assert poses and int(poses.group(1)) >= 2, reason
    shown = float(re.search(r"advanced ([0-9.]+) mm less", reason).group(1))
    assert 6.0 < shown < 12.0, reason  # the 9 mm lost, as the images of each pose see it


def test_counted_only_since_the_guide_last_moved_the_travel_ends_short(tmp_path):
    rep, records = _run(tmp_path, across=False)
    assert not rep["reached_target"] and rep["n_insertion_rerefs"] == 0, rep
    assert "beyond the insertion's travel" in rep["outcome"] and rep["robot_state_at_end"] in ("STOP", "EMERGENCY"), rep
    assert not [r for r in records if r["event"] == "CorrectionApplied" and REREF in r["detail"].get("reason", "")]
