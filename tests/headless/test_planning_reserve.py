"""Planning leaves the correction loop room on the insertion joint, and never parks the guide in the skin.

Issue 7's hit-rate runs met targets planned at 97–100 mm of the 100 mm insertion: the correction then needed
more travel than was left, and the controller refused. The plan now keeps ``insertion_reserve_mm`` unused
(sliding the guide along the needle line towards the skin where it can), and refuses, saying why, a target
that would need the guide closer to the skin than ``min_guide_skin_gap_mm``.
"""

from __future__ import annotations

import numpy as np
import pytest

from console.headless import guided_requests
from console.scenario import LesionSpec, Scenario
from console.sim_suite import suite_for_scenario
from console.worker import ProcedureWorker, State
from console.worker import events as ev
from console.worker.procedure import BiopsyProcedure, ProcedureConfig
from tracker_core.geometry import transform_points
from tracker_core.scanner import simulator_licence_path

pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]

FAST = dict(step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, volume_duration_s=1.0)


def _plan(centre: tuple[float, float, float]) -> tuple[BiopsyProcedure, list[ev.Event], np.ndarray, list[int]]:
    """Connect, scan, register, set the target and plan on a fresh simulated suite; nothing moves."""
    sc = Scenario(seed=5, lesion=LesionSpec(kind="box", center_patient_mm=centre), **FAST)
    suite = suite_for_scenario(sc).start()
    try:
        config = ProcedureConfig(scanner_url=suite.scanner_url, scanner_ws_url=suite.scanner_ws_url,
                                 scanner_ca_pem=suite.scanner_cert_pem, licence_file=simulator_licence_path(),
                                 robot_port=suite.robot.port)
        proc = BiopsyProcedure(config)
        worker = ProcedureWorker(proc, synchronous=True)
        events: list[ev.Event] = []
        worker.subscribe(lambda e: events.append(e) if not isinstance(e, ev.FrameReceived) else None)
        try:
            for req in guided_requests(sc)[:5]:  # ... SetTarget, Plan
                worker.submit(req)
            assert worker.state in (State.PLANNED, State.TARGET_SET), worker.state
            truth = suite.robot.truth()
            return proc, events, truth.T_patient_robot, list(truth.q_real)
        finally:
            worker.stop()
    finally:
        suite.stop()


def test_a_target_near_the_insertion_travel_is_planned_with_the_reserve_kept():
    # The lesion centre the hit-rate bench draws for seed 27 (there on another phantom), on this suite's phantom:
    # planned at the full 100 mm of insertion before; 5 mm are now kept.
    target = (20.2, -18.7, 1.0)
    proc, events, T_pr, _ = _plan(target)
    (plan,) = [e for e in events if isinstance(e, ev.PlanReady)]
    assert plan.reachable, plan.reason
    robot = proc.robot_model
    q = robot.from_steps(plan.q_steps)
    assert q[-1] <= 100.0 - proc.config.insertion_reserve_mm + 1e-9
    # The planned needle (FK of the commanded steps, through the simulator's true placement: registration
    # is sub-millimetre) ends on the target, and its guide stays outside the skin found in the pre-op volume.
    tip_p = transform_points(T_pr, robot.needle_tip(q))
    assert np.linalg.norm(tip_p - np.asarray(target)) < 2.0
    guide_p = transform_points(T_pr, robot.guide_pose(q)[:3, 3])
    d = np.asarray(plan.direction_patient)
    gap = float((np.asarray(plan.entry_patient) - guide_p) @ d)
    assert gap >= proc.config.min_guide_skin_gap_mm


def test_a_target_too_deep_for_the_reserve_is_refused_at_planning_with_the_reason():
    # The lesion centre the hit-rate bench draws for seed 49: about 95 mm beneath the skin along the home line.
    proc, events, _, q_real = _plan((24.5, -12.9, 13.0))
    (plan,) = [e for e in events if isinstance(e, ev.PlanReady)]
    assert not plan.reachable
    assert "from the skin" in plan.reason and "entry point nearer the target" in plan.reason
    refused = [e for e in events if isinstance(e, ev.RequestRefused)]
    assert refused and "not reachable" in refused[-1].reason
    assert proc.plan_steps is None
    assert q_real == [0] * len(q_real), "nothing moved"
