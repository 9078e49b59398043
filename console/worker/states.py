"""Procedure states (the paper's Algorithms 1 and 2) and which requests each admits.

The worker enforces the order of the guided flow here, not the UI: a request that its state does not admit
is refused with a reason that says what must happen first.
"""

from __future__ import annotations

from enum import StrEnum


class State(StrEnum):
    """Where the procedure stands. Values are the names written to the procedure log."""

    IDLE = "idle"
    """Nothing connected."""
    CONNECTED = "connected"
    """Scanner and robot links up, host control held."""
    VOLUME_ACQUIRED = "volume_acquired"
    """Pre-op 3D volume received."""
    REGISTERED = "registered"
    """T_patient_robot known (fiducials found, RMS accepted)."""
    TARGET_SET = "target_set"
    """Operator chose the lesion target (and optionally the entry)."""
    PLANNED = "planned"
    """IK found a reachable joint set-point."""
    ALIGNED = "aligned"
    """Robot moved the needle guide to the planned pose."""
    INSERTED = "inserted"
    """Initial 10 mm insertion done; the needle is visible in MRI."""
    TRACKING = "tracking"
    """Three-slice tracking and correction loop running."""
    PAUSED = "paused"
    """Tracking paused by the operator (robot holds)."""
    TARGET_REACHED = "target_reached"
    """The tip estimate is within tolerance of the target."""
    ABORTED = "aborted"
    """Stopped safely after a fault or an operator stop; the reason is logged."""
    EMERGENCY = "emergency"
    """EMERGENCY: all motion stopped; only a restart leaves this state."""

    @property
    def is_terminal(self) -> bool:
        return self in (State.TARGET_REACHED, State.ABORTED, State.EMERGENCY)


#: The order of the guided pre-op flow (used by the UI to show steps done / next).
GUIDED_STEPS: tuple[State, ...] = (
    State.IDLE, State.CONNECTED, State.VOLUME_ACQUIRED, State.REGISTERED, State.TARGET_SET,
    State.PLANNED, State.ALIGNED, State.INSERTED, State.TRACKING, State.TARGET_REACHED,
)

#: Request kind → states in which it is admitted. Emergency and Shutdown are admitted everywhere.
ADMITTED: dict[str, frozenset[State]] = {
    "Connect": frozenset({State.IDLE, State.ABORTED}),
    "AcquireVolume": frozenset({State.CONNECTED, State.VOLUME_ACQUIRED}),
    "Register": frozenset({State.VOLUME_ACQUIRED, State.REGISTERED}),
    "SetTarget": frozenset({State.REGISTERED, State.TARGET_SET, State.PLANNED}),
    "Plan": frozenset({State.TARGET_SET, State.PLANNED}),
    "Move": frozenset({State.PLANNED}),
    "InitialInsert": frozenset({State.ALIGNED}),
    "StartTracking": frozenset({State.INSERTED, State.PAUSED}),
    "PauseTracking": frozenset({State.TRACKING}),
    "StopTracking": frozenset({State.TRACKING, State.PAUSED}),
    "InsertStep": frozenset({State.PAUSED, State.INSERTED}),
    "Retract": frozenset({State.PAUSED, State.INSERTED, State.TRACKING, State.TARGET_REACHED}),
    "Replan": frozenset({State.PAUSED, State.INSERTED, State.ABORTED}),
    "Reset": frozenset({State.EMERGENCY, State.ABORTED, State.TARGET_REACHED, State.IDLE}),
}

#: What the operator must do before a request is possible, by request kind (for refusals and the UI).
PREREQUISITE: dict[str, str] = {
    "Connect": "already connected",
    "AcquireVolume": "connect the scanner and robot first",
    "Register": "acquire the pre-op volume first",
    "SetTarget": "register the robot first",
    "Plan": "choose a target first",
    "Move": "plan a reachable trajectory first",
    "InitialInsert": "move the robot to the planned pose first",
    "StartTracking": "do the initial 10 mm insertion first",
    "PauseTracking": "tracking is not running",
    "StopTracking": "tracking is not running",
    "InsertStep": "pause tracking (or finish the initial insertion) first",
    "Retract": "the needle is not inserted",
    "Replan": "pause tracking first",
    "Reset": "the procedure is still running: stop it first",
}


#: Pre-op steps that the procedure leaves behind once it is past them (a refusal then says so, not what to do
#: first), and what the operator can do instead.
PASSED_STEP_HINT: dict[str, str] = {
    "AcquireVolume": "",
    "Register": "",
    "SetTarget": "; to change the target, pause tracking and use Re-plan",
    "Plan": "; to change the trajectory, pause tracking and use Re-plan",
    "Move": "",
    "InitialInsert": "",
}


def _past_step(kind: str, state: State) -> bool:
    """True if ``state`` lies beyond every state of the guided flow in which ``kind`` is admitted."""
    order = {s: i for i, s in enumerate(GUIDED_STEPS)}
    order[State.PAUSED] = order[State.TRACKING]
    here = order.get(state)
    steps = [order[s] for s in ADMITTED.get(kind, ()) if s in order]
    return here is not None and bool(steps) and here > max(steps)


def refusal_reason(kind: str, state: State) -> str | None:
    """None if ``kind`` is admitted in ``state``; otherwise why not, in words for the operator."""
    if kind in ("Emergency", "Shutdown", "Abort"):
        return None
    if state is State.EMERGENCY and kind != "Reset":
        return "EMERGENCY is active: Reset (the links close, the robot stays stopped), then Connect again"
    admitted = ADMITTED.get(kind)
    if admitted is None:
        return f"unknown request {kind!r}"
    if state in admitted:
        return None
    if kind in PASSED_STEP_HINT and _past_step(kind, state):
        return (f"{kind} is not possible in state '{state.value}': the procedure is past this step"
                f"{PASSED_STEP_HINT[kind]}")
    return f"{kind} is not possible in state '{state.value}': {PREREQUISITE.get(kind, 'wrong state')}"
