"""The hit-rate bench's record of what a closed-loop trial's final approach decided."""

from __future__ import annotations

from console.bench.hit_rate import _counts_ahead, _final_approach, _insertion_rerefs


def test_final_decisions_are_counted_and_the_last_reason_kept():
    trace = [
        {"kind": "estimate", "tip_err_mm": 0.4},
        {"kind": "final", "decision": "look again", "to_go_mm": None, "lateral_mm": None, "reason": "not yet"},
        {"kind": "final", "decision": "step beside", "to_go_mm": 3.0, "lateral_mm": 1.6, "reason": "beside"},
        {"kind": "correction", "action": "continue", "reason": "on both sides of the target"},  # not a decision
        {"kind": "final", "decision": "look again", "to_go_mm": None, "lateral_mm": None, "reason": "not yet"},
        {"kind": "final", "decision": "reached", "to_go_mm": 0.9, "lateral_mm": 1.1,
         "reason": "tip at the end of the insertion's travel, 0.90 mm short"},
        {"kind": "state", "state": "target_reached", "reason": "tip at the end of the insertion's travel"},
    ]
    got = _final_approach(trace)
    assert got["final_decisions"] == {"look again": 2, "step beside": 1, "reached": 1}
    assert got["final_bracketed"] is False  # the correction's reason is not a final-approach decision
    assert got["final_reason"].startswith("tip at the end of the insertion's travel")


def test_a_bracketed_decision_is_flagged_and_no_final_approach_is_empty():
    trace = [{"kind": "final", "decision": "step", "to_go_mm": 0.8, "lateral_mm": 0.3,
              "reason": "0.80 mm to go on 3 estimates, with the confirmed tips of 2 positions on both sides of the "
                        "target (here -0.90 mm)"}]
    assert _final_approach(trace)["final_bracketed"] is True
    assert _final_approach([{"kind": "state", "state": "aborted", "reason": "x"}]) == {
        "final_decisions": {}, "final_bracketed": False, "final_reason": ""}


def test_the_insertion_re_references_and_the_counts_left_ahead_are_recorded():
    trace = [{"kind": "correction", "action": "reref", "reason": "predicted miss 1.2 mm <= 3 mm; 20 mm to go"},
             {"kind": "correction", "action": "reref",
              "reason": "insertion re-referenced at the end of its travel: the needle advanced 1.25 mm less than the "
                        "30.0 mm commanded over the guide's last 2 poses; counts 5 steps back (1.25 mm of travel)"},
             {"kind": "correction", "action": "continue", "reason": "insertion re-referenced (not a reref)"}]
    (why,) = _insertion_rerefs(trace)
    assert "over the guide's last 2 poses" in why
    assert _counts_ahead({"truth_q_believed_steps": [0, 1, 2, 3, 4, 400],
                          "truth_q_real_steps": [0, 1, 2, 3, 4, 395]}) == 5
    assert _counts_ahead({"truth_q_believed_steps": [400], "truth_q_real_steps": [403]}) == -3
    assert _counts_ahead({}) is None
