"""The robot link's exception tree: ``RobotError`` → refused / timeout / protocol / disconnected."""

from __future__ import annotations

from typing import Any


class RobotError(Exception):
    """Anything that went wrong talking to the robot controller."""


class RobotRefused(RobotError):  # noqa: N818 (the contract-facing name)
    """The controller refused a command (``STATUS`` with ``ok: false``); nothing changed."""

    def __init__(self, reason: str, status: dict[str, Any] | None = None, device: str = "") -> None:
        self.reason = reason
        self.status = dict(status or {})
        self.device = device
        detail = self.status.get("detail") or ""
        super().__init__(f"{device or 'command'} refused: {reason}" + (f" ({detail})" if detail else ""))


class RobotTimeout(RobotError):  # noqa: N818
    """No ``ACK_<id>`` or ``STATUS`` arrived in time."""


class RobotProtocolError(RobotError):
    """The controller sent something the contract does not allow (bad JSON, wrong echo, wrong type)."""


class RobotDisconnected(RobotError):  # noqa: N818
    """The link is closed, or silent for longer than the watchdog allows."""
