"""A retraction decided on a refined-only estimate waits for the tracker's next update when that one re-estimates the
axis (ProcedureConfig.retraction_waits_for_axis), on the real robot client against the simulated controller on
loopback: the needle is held still once, nothing moves, and the estimate on the new axis decides."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from console.worker import events as ev
from console.worker.procedure import ProcedureConfig
from robot_link import CorrectionPlan, RobotClient
from tracker_core.geometry import SlicePose
from tracker_core.localization import NeedleEstimate
from tracker_core.tracking import EstimateEvent

from .robot_context import RecordingContext, procedure_on

ENTRY = np.array([10.0, -20.0, 5.0])
AXIS = np.array([0.0, 0.6, 0.8])


def _estimate(path: str, next_path: str, interim: bool = False) -> EstimateEvent:
    est = NeedleEstimate(ENTRY, ENTRY + 43.0 * AXIS, AXIS, 0.9)
    return EstimateEvent(est, None, path, next_path, SlicePose.from_normal(ENTRY, [1.0, 0.0, 0.0]),  # type: ignore[arg-type]
                         0.0, interim=interim)


def _retraction(q: list[int]) -> CorrectionPlan:
    return CorrectionPlan("retract", "predicted miss 3.32 mm > 2.88 mm at depth 43.0 mm: retract 10.0 mm and "
                                     "re-orient", None, None, False, 3.32, 52.7, insert_mm=-10.0,
                          joints_setpoint=[v + 8 for v in q])


def _procedure(client: RobotClient, **cfg: Any) -> Any:
    # No retraction deferral here (it needs the pre-op volume): the needle is taken as deep enough.
    return procedure_on(client, min_retract_depth_mm=0.0, **cfg)


def test_a_retraction_on_a_refined_only_estimate_waits_once_for_the_axis_update(client):
    proc = _procedure(client)
    ctx = RecordingContext()
    q = list(client.wait_for_joint_state(lambda s: True, 2.0).q)
    # The axis in use is older than the next update's: the retraction becomes a hold, and nothing moves.
    proc._note_update_path(_estimate("refined_only", "full"))
    proc._act(ctx, _retraction(q))
    (held,) = [e for e in ctx.events if isinstance(e, ev.CorrectionApplied)]
    assert held.action == "hold"
    assert held.detail["reason"].startswith("retraction waits for the next update, which re-estimates the axis (")
    assert "retract 10.0 mm and re-orient" in held.detail["reason"]  # what was decided is kept in the reason
    assert proc.n_retractions == 0 and proc._holds == 1
    assert proc.n_retraction_waits == 1 and proc.summary()["n_retraction_waits"] == 1
    time.sleep(0.3)  # a retraction sent would have started by now (400 Hz steppers)
    js = client.wait_for_joint_state(lambda s: True, 2.0)
    assert list(js.q) == q and not js.moving
    # Once per wait: a second refined-only estimate before the axis update does not hold again.
    proc._note_update_path(_estimate("refined_only", "full"))
    plan = _retraction(q)
    assert proc._retraction_waiting_for_axis(plan) is plan
    assert proc.n_retraction_waits == 1
    # The full update re-estimated the axis; the next wait may hold again.
    proc._note_update_path(_estimate("full", "refined_only"))
    assert proc._retraction_waiting_for_axis(plan) is plan
    proc._note_update_path(_estimate("refined_only", "full"))
    assert proc._retraction_waiting_for_axis(plan).decision == "hold"
    assert proc.n_retraction_waits == 2  # the plans passed through unchanged were not counted


def test_only_a_retraction_on_an_axis_about_to_be_re_estimated_waits(client):
    proc = _procedure(client)
    q = list(client.wait_for_joint_state(lambda s: True, 2.0).q)
    plan = _retraction(q)
    for path, next_path, interim in (("full", "refined_only", False), ("refined_only", "refined_only", False),
                                     ("refined_only", "full", True), ("full", "full", False)):
        proc._note_update_path(_estimate(path, next_path, interim))
        assert proc._retraction_waiting_for_axis(plan) is plan, (path, next_path, interim)
    # Other decisions never wait.
    proc._note_update_path(_estimate("refined_only", "full"))
    cont = CorrectionPlan("continue", "predicted miss 1.0 mm <= 2.9 mm", None, None, False, 1.0, 50.0)
    assert proc._retraction_waiting_for_axis(cont) is cont


def test_switched_off_the_retraction_does_not_wait(client):
    assert ProcedureConfig().retraction_waits_for_axis
    proc = _procedure(client, retraction_waits_for_axis=False)
    q = list(client.wait_for_joint_state(lambda s: True, 2.0).q)
    proc._note_update_path(_estimate("refined_only", "full"))
    plan = _retraction(q)
    assert proc._retraction_waiting_for_axis(plan) is plan
    assert proc.n_retraction_waits == 0


def test_the_decision_after_a_wait_is_counted_when_it_is_not_a_retraction(client):
    proc = _procedure(client)
    ctx = RecordingContext()
    q = list(client.wait_for_joint_state(lambda s: True, 2.0).q)
    proc._note_update_path(_estimate("refined_only", "full"))
    proc._act(ctx, _retraction(q))  # held: the wait
    assert proc.n_retraction_waits == 1 and proc._wait_outcome_pending
    # Holds in between (an interim estimate, a plane from the kinematics) decide nothing.
    proc._note_update_path(_estimate("full", "refined_only", interim=True))
    proc._act(ctx, CorrectionPlan("hold", "interim estimate", None, None, False, float("nan"), float("nan")))
    assert proc._wait_outcome_pending and proc.n_retraction_waits_overturned == 0
    # The estimate on the re-measured axis says the line passes: the retraction was overturned, counted once. (An
    # operator request waits, so the worker starts no motion on these decisions.)
    ctx.requests_pending = lambda: True  # type: ignore[method-assign]
    cont = CorrectionPlan("continue", "predicted miss 1.0 mm <= 2.9 mm", None, None, False, 1.0, 50.0)
    proc._act(ctx, cont)
    assert proc.n_retraction_waits_overturned == 1 and not proc._wait_outcome_pending
    proc._act(ctx, cont)
    assert proc.n_retraction_waits_overturned == 1
    assert proc.summary()["n_retraction_waits_overturned"] == 1
    # A second wait that the new axis confirms (a retraction again) is not counted.
    proc._note_update_path(_estimate("refined_only", "full"))
    proc._act(ctx, _retraction(q))
    assert proc.n_retraction_waits == 2 and proc._wait_outcome_pending
    proc._note_update_path(_estimate("full", "refined_only"))
    proc._act(ctx, _retraction(q))
    assert proc.n_retraction_waits == 2 and proc.n_retraction_waits_overturned == 1 and not proc._wait_outcome_pending
    assert [e.action for e in ctx.events if isinstance(e, ev.CorrectionApplied)] == [
        "hold", "hold", "continue", "continue", "hold", "retract"]
    time.sleep(0.3)
    js = client.wait_for_joint_state(lambda s: True, 2.0)
    assert list(js.q) == q and not js.moving  # nothing here moved the robot
