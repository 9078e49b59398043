"""A whole biopsy without a browser: the same worker and procedure the console drives, fed a script of requests.

``run_procedure`` drives a :class:`console.worker.ProcedureWorker` (synchronous) through the guided flow and
the tracking loop and returns the report of DESIGN.md. On the simulated suite (``sim=SimSuite``) it also
injects the scenario's faults through the simulator and scores the result against the simulator's truth —
the procedure itself never sees either.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .scenario import Scenario
from .worker import ProcedureLog, ProcedureWorker, State
from .worker import events as ev
from .worker import requests as rq
from .worker.procedure import BiopsyProcedure, ProcedureConfig

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    report: dict[str, Any]
    events: list[ev.Event] = field(default_factory=list)


def guided_requests(scenario: Scenario) -> list[rq.Request]:
    """The operator's pre-op steps for a scenario, in order."""
    return [rq.Connect(), rq.AcquireVolume(), rq.Register(),
            rq.SetTarget(target_patient=scenario.target, entry_patient=scenario.entry_patient_mm),
            rq.Plan(), rq.Move(), rq.InitialInsert(depth_mm=scenario.initial_insert_mm), rq.StartTracking()]


def run_procedure(config: ProcedureConfig, scenario: Scenario, *, sim: Any = None, log_path: Path | None = None,
                  segmenter: Any = None, on_event: Callable[[ev.Event], None] | None = None,
                  keep_events: bool = False) -> RunResult:
    """Run the scenario's procedure to its end (reached, aborted or out of time) and report."""
    proc = BiopsyProcedure(config, segmenter=segmenter)
    worker = ProcedureWorker(proc, synchronous=True)
    kept: list[ev.Event] = []
    plog = ProcedureLog(log_path) if log_path is not None else None
    if plog is not None:
        worker.subscribe(plog)
    if on_event is not None:
        worker.subscribe(on_event)
    if keep_events:
        worker.subscribe(lambda e: kept.append(e) if not isinstance(e, ev.FrameReceived) else None)
    injector = None
    if sim is not None and scenario.faults:
        from .sim_faults import FaultInjector

        injector = FaultInjector(sim, scenario.faults)
        worker.subscribe(injector)
    refusals: list[str] = []
    worker.subscribe(lambda e: refusals.append(f"{e.request}: {e.reason}") if isinstance(e, ev.RequestRefused)
                     else None)
    t0 = time.time()
    try:
        for req in guided_requests(scenario):
            worker.submit(req)
            if refusals or worker.state in (State.ABORTED, State.EMERGENCY):
                break
        deadline = t0 + scenario.max_time_s
        while worker.state is State.TRACKING:
            if time.time() > deadline:
                worker.submit(rq.Abort(reason=f"time limit {scenario.max_time_s:.0f} s"))
                break
            worker.step()
    finally:
        truth = _truth(sim)
        worker.stop()
        if plog is not None:
            plog.close()
    report = _report(proc, worker.state, refusals, truth, time.time() - t0, scenario)
    return RunResult(report, kept)


def _truth(sim: Any) -> dict[str, Any] | None:
    if sim is None or getattr(sim, "robot", None) is None:
        return None
    tr = sim.robot.truth()
    return {"tip_patient_mm": np.asarray(tr.tip_patient_mm).tolist(), "q_real": list(tr.q_real),
            "q_believed": list(tr.q_believed),
            "direction_patient": np.asarray(tr.T_patient_guide[:3, 2]).tolist(),
            "robot_state": getattr(sim.robot, "state", None)}


def lesion_contains(scenario: Scenario, p: Any, margin_mm: float = 0.0) -> bool:
    """Whether a point (patient mm) lies inside the scenario's lesion."""
    le = scenario.lesion
    c = np.asarray(le.center_patient_mm)
    x = np.asarray(p, dtype=np.float64)
    if le.kind == "sphere":
        return bool(np.linalg.norm(x - c) <= le.diameter_mm / 2 + margin_mm)
    return bool(np.all(np.abs(x - c) <= np.asarray(le.size_mm) / 2 + margin_mm))


def _report(proc: BiopsyProcedure, state: State, refusals: list[str], truth: dict[str, Any] | None,
            wall_s: float, scenario: Scenario) -> dict[str, Any]:
    s = proc.summary()
    if state is State.TARGET_REACHED:
        outcome = "reached"
    elif proc.outcome and proc.outcome.startswith("aborted"):
        outcome = proc.outcome
    elif refusals:
        outcome = f"aborted: {refusals[0]}"
    else:
        outcome = f"aborted: ended in state {state.value}"
    rep: dict[str, Any] = {
        "reached_target": state is State.TARGET_REACHED,
        "outcome": outcome,
        # The plan was refused (unreachable, or no room left for the correction loop): nothing moved.
        "refused_at_planning": bool(refusals) and refusals[0].startswith("Plan:"),
        "final_state": state.value,
        "final_tip_patient_mm": s["final_tip_patient_mm"],
        "target_patient_mm": s["target_patient_mm"],
        "final_tip_to_target_mm": s["final_tip_to_target_mm"],
        "final_tip_error_mm": None,
        "n_updates": s["n_updates"],
        "n_corrections": s["n_corrections"],
        "n_retractions": s["n_retractions"],
        "n_reorients_redone": s["n_reorients_redone"],
        "n_insertion_rerefs": s["n_insertion_rerefs"],
        "n_retraction_waits": s["n_retraction_waits"],
        "n_retraction_waits_overturned": s["n_retraction_waits_overturned"],
        "n_tip_retreats": s["n_tip_retreats"],
        "n_tip_backoffs": s["n_tip_backoffs"],
        "n_tip_sections_refused": s["n_tip_sections_refused"],
        "n_entry_advances": s["n_entry_advances"],
        "n_kinematic_tips": s["n_kinematic_tips"],
        "n_tip_refiner_failures": s["n_tip_refiner_failures"],
        "n_centre_refiner_failures": s["n_centre_refiner_failures"],
        "procedure_time_s": wall_s,
        "closed_loop": scenario.closed_loop,
        "scenario": scenario.source,
    }
    if truth is not None:
        tip = np.asarray(truth["tip_patient_mm"])
        rep["truth_tip_patient_mm"] = tip.tolist()
        rep["truth_q_real_steps"] = truth["q_real"]
        rep["truth_q_believed_steps"] = truth["q_believed"]
        rep["robot_state_at_end"] = truth["robot_state"]
        rep["truth_tip_to_target_mm"] = float(np.linalg.norm(tip - np.asarray(scenario.target)))
        rep["truth_tip_in_lesion"] = lesion_contains(scenario, tip)
        if s["final_tip_patient_mm"] is not None:
            rep["final_tip_error_mm"] = float(np.linalg.norm(tip - np.asarray(s["final_tip_patient_mm"])))
    return rep
