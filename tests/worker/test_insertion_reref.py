"""The insertion re-reference at the end of the travel (ProcedureConfig.reref_insertion_at_travel_end), on the real
robot client against the simulated controller on loopback: its estimate of the steps lost, its bounds, and the
whole procedure's cap (a tip estimate biased short at a rack already at its end stop must not re-reference the
counts again after every step that could not move it), and what it counts of the guide's earlier poses."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from console.worker import events as ev
from console.worker.procedure import BiopsyProcedure
from robot_link import RobotClient

from .robot_context import RecordingContext, procedure_on

AXIS = np.array([0.0, 0.6, 0.8])
ENTRY = np.array([10.0, -20.0, 5.0])


def _imaged(proc: BiopsyProcedure, commanded_mm: float, seen_mm: float) -> None:
    """Image tips since the guide last moved: three at the first position (odometer 40 mm), then the needle held
    still ``commanded_mm`` further by the odometer, its three tips ``seen_mm`` deeper along the axis."""
    first = ENTRY + 30.0 * AXIS
    proc._inserted_mm = 40.0
    proc._depth_marks = [(40.0, first + d * AXIS) for d in (-0.1, 0.0, 0.1)]
    proc._inserted_mm = 40.0 + commanded_mm
    now = first + seen_mm * AXIS
    proc._still_tips = [now + d * AXIS for d in (-0.1, 0.0, 0.1)]
    proc._window = [(ENTRY, t, AXIS, 0.9, proc._inserted_mm) for t in proc._still_tips]


def _at_travel_end(client: RobotClient) -> Any:
    """Counts set to the end of the insertion's travel (REREF_, no motion)."""
    q = [0, 0, 0, 0, 0, 400]
    client.rereference(q)
    return client.wait_for_joint_state(lambda s: list(s.q) == q, 2.0)


def test_the_steps_lost_since_the_guide_moved_are_given_back_once_and_then_capped(client):
    proc = procedure_on(client)
    ctx = RecordingContext()
    js = _at_travel_end(client)
    _imaged(proc, 40.0, 38.5)  # 1.5 mm lost of 40 mm: 6 steps
    assert proc._insertion_shortfall() == pytest.approx((1.5, 40.0))
    assert proc._rereference_insertion(ctx, js)
    js = client.wait_for_joint_state(lambda s: s.q[-1] == 394, 2.0)
    (applied,) = [e for e in ctx.events if isinstance(e, ev.CorrectionApplied)]
    assert applied.action == "reref" and applied.q_offset_steps == [0, 0, 0, 0, 0, -6]
    assert "advanced 1.50 mm less than the 40.0 mm commanded" in applied.detail["reason"]
    assert proc.n_insertion_rerefs == 1
    # Counted from here on: the same tips again show nothing lost.
    assert proc._insertion_shortfall() == pytest.approx((0.0, 0.0))
    # A rack that did not move (at its end stop) after 4 mm more by the odometer: 4 mm "lost" (16 steps, within 10 %
    # of the 44 mm), but only 10 steps are left of the procedure's 16 (insertion_reref_max_steps).
    js = _at_travel_end(client)
    _imaged(proc, 44.0, 40.0)
    assert proc._rereference_insertion(ctx, js)
    assert client.wait_for_joint_state(lambda s: s.q[-1] == 390, 2.0).q[-1] == 390
    assert ctx.events[-1].q_offset_steps[-1] == -10 and ctx.events[-1].detail["limited"]
    # None left: never again in this procedure.
    js = _at_travel_end(client)
    _imaged(proc, 44.0, 40.0)
    assert not proc._rereference_insertion(ctx, js)
    assert client.joint_state is not None and client.joint_state.q[-1] == 400 and proc.n_insertion_rerefs == 2


def test_a_shortfall_under_the_minimum_is_left_alone(client):
    proc = procedure_on(client)
    ctx = RecordingContext()
    js = _at_travel_end(client)
    _imaged(proc, 40.0, 39.2)  # 0.8 mm: within two positions' tip error along the needle
    assert not proc._rereference_insertion(ctx, js) and not ctx.events


def test_a_short_advance_re_references_at_most_a_tenth_of_its_steps(client):
    proc = procedure_on(client)
    ctx = RecordingContext()
    js = _at_travel_end(client)
    _imaged(proc, 6.0, 3.0)  # 3 mm "lost" of 6 mm commanded (24 steps): at most 2 of them
    assert proc._rereference_insertion(ctx, js)
    assert ctx.events[-1].q_offset_steps[-1] == -2 and ctx.events[-1].detail["limited"]


def test_switched_off_nothing_is_re_referenced(client):
    proc = procedure_on(client, reref_insertion_at_travel_end=False)
    ctx = RecordingContext()
    js = _at_travel_end(client)
    _imaged(proc, 40.0, 37.0)
    assert not proc._rereference_insertion(ctx, js) and not ctx.events


AXIS_BEFORE = np.array([0.0, 0.8, 0.6])  # the needle's line at the guide's pose before a re-orientation


def _imaged_pose(proc: BiopsyProcedure, positions: list[tuple[float, float, int]], axis: Any = AXIS_BEFORE) -> None:
    """Image tips at one pose of the guide: for each (odometer (mm), depth seen along ``axis`` (mm), how many tips)
    a still position; the window holds the last position's estimates."""
    proc._depth_marks = []
    for at, depth, n in positions:
        proc._inserted_mm = at
        tips = [ENTRY + (depth + d) * axis for d in np.linspace(-0.1, 0.1, n)]
        proc._depth_marks += [(at, t) for t in tips]
    proc._window = [(ENTRY, t, axis, 0.9, proc._inserted_mm) for _, t in proc._depth_marks[-3:]]


def test_the_steps_lost_at_the_guides_earlier_poses_are_counted_too(client):
    """4 steps (1 mm) lost before a re-orientation and 1 (0.25 mm) after it: the 1 alone is under the 1 mm minimum
    (sphere 600046, nineteenth session), both together are re-referenced; each pose is measured along its own line."""
    proc = procedure_on(client)
    ctx = RecordingContext()
    js = _at_travel_end(client)
    _imaged_pose(proc, [(20.0, 10.0, 3), (30.0, 19.6, 3), (40.0, 29.0, 3)])  # 20 mm commanded, 19 seen
    proc._close_depth_pose()  # the guide is about to move
    assert proc._depth_marks == [] and proc._closed_depth_poses == [pytest.approx((1.0, 20.0))]
    _imaged(proc, 10.0, 9.75)  # after the re-orientation, along AXIS
    assert proc._insertion_shortfall() == pytest.approx((1.25, 30.0))
    assert proc._rereference_insertion(ctx, js)
    assert client.wait_for_joint_state(lambda s: s.q[-1] == 395, 2.0).q[-1] == 395
    (applied,) = [e for e in ctx.events if isinstance(e, ev.CorrectionApplied)]
    assert applied.q_offset_steps[-1] == -5 and not applied.detail["limited"]
    assert ("1.25 mm less than the 30.0 mm commanded over the guide's last 2 poses (1.00, 0.25 mm, the oldest first"
            in applied.detail["reason"])
    # Re-referenced: the earlier poses are not counted again.
    assert proc._closed_depth_poses == [] and proc._insertion_shortfall() == pytest.approx((0.0, 0.0))


def test_a_pose_whose_tips_advanced_more_than_commanded_does_not_cancel_another_pose_s_loss(client):
    """Sphere 900050 (twentieth session): 2.34, 1.07 and -1.59 mm over three poses with 4.25 mm lost; the negative
    share is the tip estimates' error at that pose, not steps that could be given back."""
    proc = procedure_on(client)
    ctx = RecordingContext()
    js = _at_travel_end(client)
    _imaged_pose(proc, [(20.0, 10.0, 1), (40.0, 28.5, 1)])  # 1.5 mm lost
    proc._close_depth_pose()
    _imaged(proc, 10.0, 10.8)  # its tips 0.8 mm further than commanded
    assert proc._pose_shares() == (pytest.approx([1.5, -0.8]), pytest.approx(30.0))
    assert proc._insertion_shortfall() == pytest.approx((1.5, 30.0))  # not 0.7, under the 1 mm minimum
    assert proc._rereference_insertion(ctx, js)
    assert ctx.events[-1].q_offset_steps[-1] == -6
    assert "(1.50, -0.80 mm, the oldest first; a negative one counts as none)" in ctx.events[-1].detail["reason"]


def test_without_the_earlier_poses_only_the_steps_lost_since_the_guide_moved_count(client):
    proc = procedure_on(client, insertion_reref_across_guide_moves=False)
    ctx = RecordingContext()
    js = _at_travel_end(client)
    _imaged_pose(proc, [(20.0, 10.0, 3), (40.0, 29.0, 3)])
    proc._close_depth_pose()
    _imaged(proc, 10.0, 9.75)
    assert proc._insertion_shortfall() == pytest.approx((0.25, 10.0))
    assert not proc._rereference_insertion(ctx, js) and not ctx.events


def test_a_pose_imaged_at_one_position_keeps_nothing_and_one_tip_at_an_end_is_enough(client):
    proc = procedure_on(client)
    _imaged_pose(proc, [(20.0, 10.0, 5)])  # nothing commanded between its ends
    proc._close_depth_pose()
    assert proc._closed_depth_poses == [] and proc._depth_marks == []
    # Far from the target the needle is imaged once per position: a pose whose ends have one tip each still counts.
    _imaged_pose(proc, [(20.0, 10.0, 1), (25.0, 15.0, 1), (30.0, 18.5, 1)])
    proc._close_depth_pose()
    assert proc._closed_depth_poses == [pytest.approx((1.5, 10.0))]
