"""The guided flow's order is enforced by the worker's state table, not by the UI."""

from __future__ import annotations

import pytest

from console.worker.states import ADMITTED, GUIDED_STEPS, State, refusal_reason


@pytest.mark.parametrize("state", list(State))
def test_emergency_and_abort_are_admitted_in_every_state(state):
    assert refusal_reason("Emergency", state) is None
    assert refusal_reason("Abort", state) is None


def test_steps_cannot_be_skipped():
    assert refusal_reason("Plan", State.CONNECTED) is not None
    assert "choose a target first" in (refusal_reason("Plan", State.REGISTERED) or "")
    assert "register the robot first" in (refusal_reason("SetTarget", State.VOLUME_ACQUIRED) or "")
    assert refusal_reason("Move", State.TARGET_SET) is not None
    assert refusal_reason("StartTracking", State.ALIGNED) is not None


def test_a_step_already_passed_is_refused_as_passed_not_as_missing():
    why = refusal_reason("Plan", State.TRACKING) or ""
    assert "past this step" in why and "Re-plan" in why and "choose a target first" not in why
    assert "past this step" in (refusal_reason("Register", State.PAUSED) or "")
    assert "past this step" in (refusal_reason("Move", State.INSERTED) or "")
    assert "past this step" not in (refusal_reason("Move", State.TARGET_SET) or "x")  # not yet there: what first
    assert refusal_reason("Plan", State.PLANNED) is None  # re-planning before the move stays possible


def test_each_guided_step_admits_the_request_that_leads_to_the_next():
    leads_to = {State.IDLE: "Connect", State.CONNECTED: "AcquireVolume", State.VOLUME_ACQUIRED: "Register",
                State.REGISTERED: "SetTarget", State.TARGET_SET: "Plan", State.PLANNED: "Move",
                State.ALIGNED: "InitialInsert", State.INSERTED: "StartTracking"}
    for state in GUIDED_STEPS[:-2]:
        assert refusal_reason(leads_to[state], state) is None


def test_only_reset_leaves_emergency():
    for kind in ADMITTED:
        why = refusal_reason(kind, State.EMERGENCY)
        if kind == "Reset":
            assert why is None
        else:
            assert why is not None and "EMERGENCY" in why
