"""The EMERGENCY stop: a red button at the top of the main panel, in every state and for every browser
(viewers too — stopping must never wait for control), plus the Escape / Shift+E shortcuts (app.py)."""

from __future__ import annotations

from typing import Any

import viser

from console.ui.model import Snapshot
from console.worker import State

from .base import PanelContext


class EmergencyPanel:
    def __init__(self, ctx: PanelContext) -> None:
        self.ctx = ctx
        self.button = ctx.server.gui.add_button("EMERGENCY STOP", color="red", icon=viser.Icon.HAND_STOP,
                                                hint="Stop all robot motion now (Esc or Shift+E)")
        self.button.on_click(self._clicked)

    def _clicked(self, event: Any) -> None:
        self.ctx.emergency(event.client)

    def update(self, s: Snapshot) -> None:
        label = "EMERGENCY ACTIVE — restart required" if s.state is State.EMERGENCY else "EMERGENCY STOP"
        if self.button.label != label:
            self.button.label = label
