"""``bench hit-rate``: randomised biopsies with stepper skipping, open loop (kinematics only) vs closed loop.

For each lesion kind (the paper's 23×14×7 mm box and a 5 mm sphere) and each seed, the same randomised
scenario (lesion position, skip probability, a pressure drop during the alignment) runs twice on a fresh
simulated suite: once open loop, once with the three-slice tracker and correction loop. A hit is a
procedure that ended "reached" with the simulator's REAL needle tip inside the lesion; a "reached" with the
tip outside is a false success (counted apart: the worst outcome), and a procedure that ended safely
(aborted) is a miss wherever the tip happened to be.
A drawn lesion whose plan is refused (the target needs more of the insertion's travel than the plan may use,
``ProcedureConfig.insertion_reserve_mm``: nothing moves) is not a biopsy: it is recorded in
``refused_at_planning`` and the next seed is drawn, until ``trials`` biopsies ran (at most ``3 × trials`` draws).
Options: ``trials=N`` (per lesion kind, default 50; ``--quick`` 3), ``kinds=box,sphere``, ``centre_sigma_mm=S``
(``ProcedureConfig.centre_sigma_mm``; default the tracker's choice: 0.3 mm with the centre refiner, 0.7 with
centroids; the summary records None then), ``min_retract_depth_mm=D`` (``ProcedureConfig.min_retract_depth_mm``,
the retraction deferral; default the configuration's; the summary records the value used).
Every closed-loop trial that did not hit keeps its ``trace`` (console/bench/trial_trace.py: each estimate's
error against the simulator's real needle, the skipped steps not yet corrected, each correction and state), so
that a miss can be explained without re-running it: the run's timing, and so its skips, is not repeatable.
Every closed-loop trial also records what its final approach decided (``final_decisions``: the count of each
``FinalApproach`` decision; ``final_bracketed``; ``final_reason``, the last decision's), and the summary counts
per lesion kind the closed-loop trials that stepped on beside the target, were bracketed, or were reached at the
end of the insertion's travel (``{kind}_closed_loop_trials_step_beside`` / ``_bracketed`` /
``_reached_at_travel_end``), and those that re-oriented again in place after a re-orientation that lost steps or
re-referenced the insertion at the end of its travel, or held a retraction for the axis's re-estimate
(``_reorientation_redone`` / ``_insertion_rereferenced`` / ``_retraction_waited``; per trial ``n_reorients_redone`` /
``n_insertion_rerefs`` / ``n_retraction_waits``, with ``n_retraction_waits_overturned`` those whose next decision on
the re-estimated axis was not a retraction, and for a closed-loop trial ``insertion_rerefs``, each
re-reference's reason). Every trial records ``insertion_counts_ahead_steps``: by how many steps the controller's
insertion count ends ahead of the real joint (the simulator's truth), the insertion's lost steps not given back.
"""

from __future__ import annotations

import argparse
from typing import Any

from tqdm import tqdm

from console.worker.procedure import ProcedureConfig

from .procedure_runs import extra_options, randomised_scenario, run_trial


def _final_approach(trace: list[dict[str, Any]]) -> dict[str, Any]:
    """What the final approach of a closed-loop trial decided (its ``FinalApproach`` events): how often each
    decision, whether any was bracketed, and the last decision's reason (for a hit, the rule that reached)."""
    final = [t for t in trace if t["kind"] == "final"]
    counts: dict[str, int] = {}
    for t in final:
        counts[t["decision"]] = counts.get(t["decision"], 0) + 1
    return {"final_decisions": counts,
            "final_bracketed": any("on both sides of the target" in t["reason"] for t in final),
            "final_reason": final[-1]["reason"] if final else ""}


def _insertion_rerefs(trace: list[dict[str, Any]]) -> list[str]:
    """The reasons of a closed-loop trial's insertion re-references at the end of the travel (what the images showed
    lost, over how many poses of the guide, how many steps given back)."""
    return [t["reason"] for t in trace if t["kind"] == "correction" and t["action"] == "reref"
            and t["reason"].startswith("insertion re-referenced")]


def _counts_ahead(rep: dict[str, Any]) -> int | None:
    """By how many steps the controller's insertion count is ahead of the real joint at the end (the simulator's
    truth; negative: behind, e.g. re-referenced by more than was lost)."""
    believed, real = rep.get("truth_q_believed_steps"), rep.get("truth_q_real_steps")
    if not believed or not real:
        return None
    return int(believed[-1]) - int(real[-1])


def run(args: argparse.Namespace) -> dict[str, Any]:
    opts = extra_options(args)
    n = int(opts.get("trials", 3 if args.quick else 50))
    kinds = opts.get("kinds", "box,sphere").split(",")
    overrides: dict[str, Any] = {key: float(opts[key])
                                 for key in ("centre_sigma_mm", "min_retract_depth_mm") if key in opts}
    trials: list[dict[str, Any]] = []
    refusals: list[dict[str, Any]] = []
    # None: the tracker's choice (0.3 mm with the centre refiner, 0.7 with centroids; ProcedureConfig.centre_sigma_mm)
    summary: dict[str, Any] = {
        "centre_sigma_mm": overrides.get("centre_sigma_mm"),
        "min_retract_depth_mm": overrides.get("min_retract_depth_mm", ProcedureConfig().min_retract_depth_mm)}
    for kind in kinds:
        hits = {True: 0, False: 0}
        false_claims = {True: 0, False: 0}
        refused: list[dict[str, Any]] = []
        done = 0
        bar = tqdm(total=n, desc=f"hit-rate {kind}")
        for i in range(3 * n):
            if done == n:
                break
            seed = args.seed * 100_000 + i
            pair: list[tuple[bool, dict[str, Any]]] = []
            for closed in (False, True):
                sc = randomised_scenario(seed, lesion_kind=kind, closed_loop=closed)
                rep = run_trial(sc, procedure_overrides=overrides or None, trace=closed).report
                if rep.get("refused_at_planning"):
                    refused.append({"lesion": kind, "seed": seed, "closed_loop": closed,
                                    "target_patient_mm": list(sc.target), "outcome": rep["outcome"]})
                    break  # the same plan for the other loop: not a biopsy either way
                pair.append((closed, rep))
            if len(pair) < 2:
                continue
            for closed, rep in pair:
                inside = bool(rep.get("truth_tip_in_lesion"))
                hit = bool(rep["reached_target"]) and inside
                hits[closed] += hit
                false_claims[closed] += bool(rep["reached_target"]) and not inside
                trials.append({"lesion": kind, "seed": seed, "closed_loop": closed, "hit": hit,
                               "truth_tip_in_lesion": inside,
                               "outcome": rep["outcome"], "truth_tip_to_target_mm": rep.get("truth_tip_to_target_mm"),
                               "final_tip_error_mm": rep.get("final_tip_error_mm"),
                               "n_updates": rep["n_updates"], "n_corrections": rep["n_corrections"],
                               "n_retractions": rep["n_retractions"], "n_tip_retreats": rep["n_tip_retreats"],
                               "n_tip_backoffs": rep["n_tip_backoffs"],
                               "n_tip_sections_refused": rep["n_tip_sections_refused"],
                               "n_entry_advances": rep["n_entry_advances"],
                               "n_reorients_redone": rep["n_reorients_redone"],
                               "n_insertion_rerefs": rep["n_insertion_rerefs"],
                               "n_retraction_waits": rep["n_retraction_waits"],
                               "n_retraction_waits_overturned": rep["n_retraction_waits_overturned"],
                               "insertion_counts_ahead_steps": _counts_ahead(rep),
                               "n_kinematic_tips": rep["n_kinematic_tips"],
                               "n_refiner_failures": [rep["n_tip_refiner_failures"],
                                                      rep["n_centre_refiner_failures"]],
                               "procedure_time_s": rep["procedure_time_s"],
                               **(_final_approach(rep["trace"]) if closed else {}),
                               **({"insertion_rerefs": _insertion_rerefs(rep["trace"])} if closed else {}),
                               **({"trace": rep["trace"]} if closed and not hit else {})})
            done += 1
            bar.update()
        bar.close()
        if done < n:
            raise RuntimeError(f"hit-rate {kind}: only {done} of {3 * n} drawn lesions could be planned "
                               f"({len(refused)} refused at planning: {refused[-1]['outcome'] if refused else ''})")
        summary[f"{kind}_refused_at_planning"] = len(refused)
        closed_trials = [t for t in trials if t["lesion"] == kind and t["closed_loop"]]
        for key, counted in (("step_beside", lambda t: t["final_decisions"].get("step beside", 0) > 0),
                             ("bracketed", lambda t: t["final_bracketed"]),
                             ("reached_at_travel_end", lambda t: "end of the insertion's travel" in t["final_reason"]),
                             ("reorientation_redone", lambda t: t["n_reorients_redone"] > 0),
                             ("insertion_rereferenced", lambda t: t["n_insertion_rerefs"] > 0),
                             ("retraction_waited", lambda t: t["n_retraction_waits"] > 0)):
            summary[f"{kind}_closed_loop_trials_{key}"] = sum(1 for t in closed_trials if counted(t))
        refusals.extend(refused)
        summary[f"{kind}_closed_loop_hit_rate"] = hits[True] / n
        summary[f"{kind}_open_loop_hit_rate"] = hits[False] / n
        summary[f"{kind}_closed_loop_false_success_rate"] = false_claims[True] / n
        summary[f"{kind}_open_loop_false_success_rate"] = false_claims[False] / n
    first = kinds[0]
    summary["closed_loop_hit_rate"] = summary[f"{first}_closed_loop_hit_rate"]
    summary["open_loop_hit_rate"] = summary[f"{first}_open_loop_hit_rate"]
    summary["n_trials"] = n
    summary["lesion_kinds"] = kinds
    return {"trials": trials, "refused_at_planning": refusals, "summary": summary}
