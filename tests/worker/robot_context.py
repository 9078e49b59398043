"""What the worker-level procedure tests share: the worker's side of a procedure step (its state and the events it
publishes, recorded), and a procedure whose robot link is the real client on a simulated controller on loopback."""

from __future__ import annotations

from typing import Any

from console.worker import events as ev
from console.worker.procedure import BiopsyProcedure, ProcedureConfig, _Links
from console.worker.states import State
from robot_link import RobotClient


class RecordingContext:
    """The worker's side of a procedure step: the state, and the events it publishes (recorded)."""

    def __init__(self) -> None:
        self.events: list[ev.Event] = []
        self.state = State.TRACKING

    def set_state(self, new: State, reason: str = "") -> None:
        self.state = new

    def publish(self, event: ev.Event) -> None:
        self.events.append(event)

    def requests_pending(self) -> bool:
        return False


def procedure_on(client: RobotClient, **cfg: Any) -> BiopsyProcedure:
    """A procedure configured with ``cfg`` whose only link is ``client`` (the robot)."""
    proc = BiopsyProcedure(ProcedureConfig(**cfg))
    proc.links = _Links(None, None, client, "", "", {})  # type: ignore[arg-type]  # the robot link only
    return proc
