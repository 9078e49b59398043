"""Step 1: connect the scanner and the robot; shows what the procedure reports about each link (system,
versions, endpoint, host control, latency, robot model and joints), whatever keys it uses."""

from __future__ import annotations

from typing import Any

import viser

from console.ui.model import Snapshot
from console.worker.requests import Connect

from .base import PanelContext, card, esc, gate, on_request

#: Friendlier labels (and units) for keys the procedures use; other keys are shown as they are.
_LABELS: dict[str, tuple[str, str]] = {
    "has_control": ("host control", ""), "host_control": ("host control", ""),
    "rtt_ms_median": ("latency (RTT)", " ms"), "latency_ms": ("latency", " ms"),
    "supply_kPa": ("supply", " kPa"), "url": ("endpoint", ""),
    "realtime_template": ("real-time template", ""), "volume_template": ("volume template", ""),
}
_FIRST = ("name", "model", "system", "version", "url", "host", "port", "has_control", "host_control",
          "rtt_ms_median", "latency_ms")


def fmt_value(v: Any, unit: str = "") -> str:
    """One value as escaped HTML text (dicts and lists compacted)."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.1f}{unit}"
    if isinstance(v, dict):
        return esc(", ".join(f"{k}: {x}" for k, x in list(v.items())[:4]))
    if isinstance(v, list | tuple):
        return esc(", ".join(str(x) for x in v))
    return esc(v) + unit


def link_rows(d: dict[str, Any]) -> list[tuple[str, str]]:
    keys = [k for k in _FIRST if k in d] + [k for k in d if k not in _FIRST]
    return [(_LABELS.get(k, (k.replace("_", " "), ""))[0], fmt_value(d[k], _LABELS.get(k, ("", ""))[1]))
            for k in keys]


def link_name(d: dict[str, Any]) -> str:
    """A short name for the header line."""
    for k in ("name", "model"):
        if d.get(k):
            return str(d[k])
    sysinfo = d.get("system")
    if isinstance(sysinfo, dict):
        for k in ("manufacturerModel", "name", "model"):
            if sysinfo.get(k):
                return str(sysinfo[k])
    return str(d.get("url") or d.get("host") or "?")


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
        self.info.content = (card("Scanner", link_rows(c.scanner), accent="#3fb950")
                             + card("Robot", link_rows(c.robot), accent="#3fb950"))
