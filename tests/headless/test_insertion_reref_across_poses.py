"""The insertion re-reference at the end of the travel counts the steps lost at the guide's earlier poses too
(ProcedureConfig.insertion_reref_across_guide_moves), headless over the real links: the insertion loses 39 steps
(9.75 mm) while tracked before the loop re-orients, and the counts end the travel short of the target."""

from __future__ import annotations

import re
from typing import Any

import pytest

from console.bench.procedure_runs import run_trial
from console.scenario import FaultSpec, LesionSpec, Scenario
from console.worker import read_log

pytestmark = [pytest.mark.timeout(900), pytest.mark.slow]

REREF = "insertion re-referenced at the end of its travel"


def _run(tmp_path: Any, across: bool, attempt: int = 0) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """A box lesion whose centre is planned at the full 100 mm of the insertion (no reserve kept, 3 mm tolerance).
    Twelve pitch steps lost while aligning make the line miss, so the loop retracts and re-orients once the needle
    is deep enough; before that, after the 2nd, 4th and 6th estimates, the insertion's next 13 steps are lost each
    time. By the counts the travel then ends 3.5-5 mm short of the target (its depth along the re-oriented line
    differs from the plan's), beyond the 3 mm tolerance; the re-reference may give back 16 steps (4 mm,
    ``insertion_reref_max_steps``). The steps lost since the guide last moved are far fewer than its 1 mm minimum.
    After each re-orientation the tip cut, planned 9 mm too deep, misses and retreats; before the tracker moved a
    retreat's find back onto the shaft (``TrackerConfig.tip_backoff_after_retreat``), the five-level segmenter's
    detection of the tip's bloom there gave first axes 5-14° off, and the loop retracted four times instead of
    reaching the end of the travel (one CI run, and both of two runs side by side). With 12 steps lost each time
    the travel ended 3.4-3.9 mm short in seven runs (two of them with the backoff), and 2.8 mm short in a CI run
    with it: within the tolerance, where the trial is reached at the end of the travel and neither rule is asked.
    13 steps put it 5.0 mm short (two runs).
    Where a run still ends within reach (which burst lands in which motion follows the loop's timing) it shows
    neither rule, and the test runs it once more (``attempt``)."""
    sc = Scenario(seed=5, lesion=LesionSpec(kind="box", center_patient_mm=(20.2, -18.7, 1.0)), target_tolerance_mm=3.0,
                  step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, volume_duration_s=1.0, max_time_s=300.0,
                  faults=(FaultSpec("skip", after_state="planned", params={"joint": "pitch", "steps": 12}),
                          *(FaultSpec("skip", after_update=u, params={"joint": "insertion", "steps": 13})
                            for u in (2, 4, 6))))
    log = tmp_path / f"across{int(across)}_{attempt}.jsonl"
    rep = run_trial(sc, log_path=log, procedure_overrides={
        "insertion_reserve_mm": 0.0, "insertion_reref_across_guide_moves": across}).report
    records = read_log(log)
    assert records[-1]["event"] == "ProcedureEnded" and records[-1]["outcome"] == rep["outcome"]
    assert rep["n_retractions"] >= 1, rep  # the guide moved after the insertion lost its steps
    return rep, records


def test_steps_lost_before_a_reorientation_are_re_referenced_at_the_end_of_the_travel(tmp_path):
    """The re-reference counts the earlier poses. How much of the 9 mm the images see varies from run to run: a
    burst lost in a retraction is not imaged, and each pose's estimate carries two positions' tip errors (one run
    saw 3.8 mm, another 8.9, and one ended 1.7 mm short of the target after it, its line 2.5 mm beside the target);
    so the run must re-reference by what the poses showed and end decided, and reaches in most runs."""
    for attempt in range(2):
        rep, records = _run(tmp_path, across=True, attempt=attempt)
        if rep["reached_target"]:
            assert rep["truth_tip_in_lesion"], rep
        else:
            assert rep["outcome"].startswith("aborted: ") and rep["robot_state_at_end"] in ("STOP", "EMERGENCY"), rep
        rerefs = [r for r in records if r["event"] == "CorrectionApplied" and REREF in r["detail"].get("reason", "")]
        if rerefs or not rep["reached_target"]:
            break  # reached by the re-reference, or ended short of the target: the rule was asked
    assert rerefs and rep["n_insertion_rerefs"] == len(rerefs), (rerefs, rep)
    rr = rerefs[0]
    reason = rr["detail"]["reason"]
    poses = re.search(r"over the guide's last (\d+) poses \(([-0-9., ]+) mm, the oldest first", reason)
    assert poses and int(poses.group(1)) >= 2, reason
    parts = [float(v) for v in poses.group(2).split(",")]
    shown = float(re.search(r"advanced ([0-9.]+) mm less", reason).group(1))
    assert len(parts) == int(poses.group(1)), reason
    assert sum(max(v, 0.0) for v in parts) == pytest.approx(shown, abs=0.02), reason  # a negative share counts as none
    assert 2.0 < shown < 14.0, reason  # of the 9.75 mm lost: more than the 1 mm minimum, within reason
    # Given back in whole steps, at most the procedure's 16 (insertion_reref_max_steps) in all, never more than lost.
    steps = [-r["q_offset_steps"][-1] for r in rerefs]
    assert all(r["q_offset_steps"][:-1] == [0] * 5 for r in rerefs) and 0 < sum(steps) <= 16, steps
    assert rep["truth_q_believed_steps"][-1] - rep["truth_q_real_steps"][-1] >= 0, rep


def test_counted_only_since_the_guide_last_moved_the_travel_ends_short(tmp_path):
    for attempt in range(2):
        rep, records = _run(tmp_path, across=False, attempt=attempt)
        if not rep["reached_target"]:
            break
        assert rep["truth_tip_in_lesion"], rep  # the travel reached the target after all: the rule was not asked
    assert not rep["reached_target"] and rep["n_insertion_rerefs"] == 0, rep
    assert "beyond the insertion's travel" in rep["outcome"] and rep["robot_state_at_end"] in ("STOP", "EMERGENCY"), rep
    assert not [r for r in records if r["event"] == "CorrectionApplied" and REREF in r["detail"].get("reason", "")]
