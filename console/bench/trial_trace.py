"""A benchmark trial's trace against the simulator's truth: what each estimate got wrong, what the loop did.

The hit-rate bench keeps one for every closed-loop trial that did not hit, so that a miss or a false success
in the report can be explained without re-running it (the procedure's timing, and with it the stepper skips,
differs from run to run). Simulator only: it reads ``SimRobotController.truth()``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from console.worker import events as ev


class TrialTrace:
    """Subscribe to a procedure's events (``run_procedure(on_event=...)``); ``records`` holds, in order, one
    compact dict per needle estimate, correction, final-approach decision and state change.

    An estimate's record: ``tip_err_mm`` (estimate to the real tip), ``tip_along_mm`` (the estimate's depth
    beyond the real tip along the real needle: + too deep), ``axis_err_deg``, ``true_ahead_mm`` (the real
    tip's distance short of the target along the real needle), ``true_miss_mm`` (the real needle line's
    lateral miss of the target), ``lost_steps`` (real minus believed joint counts: the skips the controller has
    not been told of), and the estimate's own flags."""

    def __init__(self, sim: Any, target_patient_mm: Any) -> None:
        self._sim = sim
        self._target = np.asarray(target_patient_mm, dtype=np.float64)
        self.records: list[dict[str, Any]] = []

    def __call__(self, e: ev.Event) -> None:
        if isinstance(e, ev.NeedleEstimate):
            self.records.append(self._estimate(e))
        elif isinstance(e, ev.CorrectionApplied):
            self.records.append({"kind": "correction", "action": e.action,
                                 "predicted_miss_mm": round(float(e.predicted_miss_mm), 2),
                                 "offset_steps": list(e.q_offset_steps),
                                 "reason": str(e.detail.get("reason", ""))[:300]})
        elif isinstance(e, ev.FinalApproach):
            self.records.append({"kind": "final", "decision": e.decision,
                                 "to_go_mm": None if e.to_go_mm is None else round(float(e.to_go_mm), 2),
                                 "lateral_mm": None if e.lateral_mm is None else round(float(e.lateral_mm), 2),
                                 "reason": e.reason[:300]})
        elif isinstance(e, ev.StateChanged):
            self.records.append({"kind": "state", "state": str(e.new), "reason": str(e.reason)[:300]})

    def _estimate(self, e: ev.NeedleEstimate) -> dict[str, Any]:
        truth = self._sim.robot.truth()
        tip = np.asarray(truth.tip_patient_mm, dtype=np.float64)
        d = np.asarray(truth.T_patient_guide[:3, 2], dtype=np.float64)
        est_tip = np.asarray(e.tip_patient, dtype=np.float64)
        axis = np.asarray(e.axis_patient, dtype=np.float64)
        v = self._target - tip
        cos = min(1.0, abs(float(axis @ d)) / max(float(np.linalg.norm(axis)), 1e-12))
        return {"kind": "estimate", "tip_source": e.tip_source, "movement": e.movement,
                "refined_only": e.refined_only, "interim": e.interim, "plane_from_prior": e.plane_from_prior,
                "tip_err_mm": round(float(np.linalg.norm(est_tip - tip)), 2),
                "tip_along_mm": round(float((est_tip - tip) @ d), 2),
                "axis_err_deg": round(float(np.degrees(np.arccos(cos))), 2),
                "true_ahead_mm": round(float(v @ d), 2),
                "true_miss_mm": round(float(np.linalg.norm(v - (v @ d) * d)), 2),
                "lost_steps": [int(r) - int(b) for r, b in zip(truth.q_real, truth.q_believed, strict=True)]}
