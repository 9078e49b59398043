"""The procedure log as the operator sees it (newest first; refusals amber, faults red). The full,
append-only log is the worker's ``ProcedureLog`` file; this is a view of the latest lines."""

from __future__ import annotations

import time

from console.ui.model import Snapshot

from .base import PanelContext, esc

_COLOURS = {"info": "#c9d1d9", "warn": "#d29922", "error": "#f85149"}


class LogPanel:
    def __init__(self, ctx: PanelContext, lines: int = 40) -> None:
        self.html = ctx.server.gui.add_html("<div style='font-size:11px;color:#8b949e'>No events yet.</div>")
        self.lines = lines
        self._key: tuple[int, float] | None = None

    def update(self, s: Snapshot) -> None:
        key = (len(s.log), s.log[-1].t_unix_s if s.log else 0.0)
        if key == self._key:
            return
        self._key = key
        rows = []
        for line in reversed(s.log[-self.lines:]):
            t = time.strftime("%H:%M:%S", time.localtime(line.t_unix_s))
            rows.append(f"<div class='log-{line.level}' style='color:{_COLOURS.get(line.level, '#c9d1d9')};"
                        f"font-family:monospace;font-size:11px;white-space:pre-wrap'>{t} {esc(line.text)}</div>")
        self.html.content = "<div id='event-log'>" + "".join(rows) + "</div>"
