"""Step 1: connect the scanner and the robot; shows versions, host control and latency."""

from __future__ import annotations

from typing import Any

import viser

from console.ui.model import Snapshot
from console.worker.requests import Connect

from .base import PanelContext, card, esc, gate, on_request


def _fmt(d: dict[str, Any], key: str, unit: str = "") -> str:
    v = d.get(key)
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.1f}{unit}"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return esc(v) + unit


class ConnectPanel:
    def __init__(self, ctx: PanelContext) -> None:
        self.ctx = ctx
        gui = ctx.server.gui
        with gui.add_folder("1 · Connect"):
            self.button = gui.add_button("Connect", icon=viser.Icon.PLUG_CONNECTED)
            self.info = gui.add_html("<div style='color:#8b949e;font-size:12px'>Not connected.</div>")
        on_request(self.button, ctx, lambda: Connect())
        self._seq = -1

    def update(self, s: Snapshot) -> None:
        gate(self.button, "Connect", s.state, "connected")
        c = s.connection
        if c is None or c.seq == self._seq:
            return
        self._seq = c.seq
        sc, rb = c.scanner, c.robot
        self.info.content = (
            card("Scanner", [("system", _fmt(sc, "name")), ("version", _fmt(sc, "version")),
                             ("endpoint", _fmt(sc, "url")), ("host control", _fmt(sc, "host_control")),
                             ("latency", _fmt(sc, "latency_ms", " ms"))], accent="#3fb950")
            + card("Robot", [("controller", _fmt(rb, "name")), ("version", _fmt(rb, "version")),
                             ("endpoint", _fmt(rb, "url")), ("supply", _fmt(rb, "supply_kPa", " kPa")),
                             ("latency", _fmt(rb, "latency_ms", " ms"))], accent="#3fb950"))
