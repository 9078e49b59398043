"""Step 4: choose the target (and optionally the entry). Click a slice plane in the 3D view (shift-click:
entry), or type patient LPS coordinates; the picked point is drawn on all three planes, which move to pass
through it. "Confirm target" sends ``SetTarget`` to the worker."""

from __future__ import annotations

from typing import Any

import numpy as np
import viser

from console.ui.model import Snapshot
from console.ui.selection import PICK_MODES, Selection
from console.worker.requests import SetTarget

from .base import PanelContext, card, gate, set_value

_MODE_LABELS = {"target": "Target", "entry": "Entry", "measure": "Measure"}
_LABEL_MODES = {v: k for k, v in _MODE_LABELS.items()}


def _fmt(p: np.ndarray | list[float] | None) -> str:
    if p is None:
        return "—"
    return "(" + ", ".join(f"{float(x):.1f}" for x in p) + ") mm"


class TargetPanel:
    def __init__(self, ctx: PanelContext, selection: Selection) -> None:
        self.ctx = ctx
        self.sel = selection
        gui = ctx.server.gui
        with gui.add_folder("4 · Target"):
            gui.add_html("<div style='font-size:12px;color:#8b949e'>Click a slice plane in the 3D view to "
                         "place the <b style='color:#ffa94d'>target</b>; shift-click places the entry.</div>")
            self.mode = gui.add_dropdown("Click sets", tuple(_MODE_LABELS[m] for m in PICK_MODES),
                                         initial_value="Target")
            self.target = gui.add_vector3("Target LPS (mm)", (0.0, 0.0, 0.0), step=0.5)
            self.use_entry = gui.add_checkbox("Use entry point", False)
            self.entry = gui.add_vector3("Entry LPS (mm)", (0.0, 0.0, 0.0), step=0.5)
            self.button = gui.add_button("Confirm target", icon=viser.Icon.CROSSHAIR)
            self.info = gui.add_html("<div style='font-size:12px;color:#8b949e'>No target yet.</div>")
        self.mode.on_update(self._mode_changed)
        self.target.on_update(self._target_typed)
        self.entry.on_update(self._entry_typed)
        self.use_entry.on_update(self._use_entry_changed)
        self.button.on_click(self._confirm)
        self._sel_version = -1
        self._key: object = None

    # ------------------------------------------------------------------ browser → selection
    def _allowed(self, event: Any) -> bool:
        if event.client is None:  # our own programmatic update
            return False
        if not self.ctx.may_control(event.client):
            self.ctx.notify(event.client, "View only", "Take control to change the target.", "yellow")
            self._sel_version = -1  # restore the widgets from the selection
            return False
        return True

    def _mode_changed(self, event: Any) -> None:
        if self._allowed(event):
            self.sel.mode = _LABEL_MODES[self.mode.value]  # type: ignore[assignment]

    def _target_typed(self, event: Any) -> None:
        if self._allowed(event):
            self.sel.set_target(np.asarray(self.target.value))

    def _entry_typed(self, event: Any) -> None:
        if self._allowed(event) and self.use_entry.value:
            self.sel.set_entry(np.asarray(self.entry.value))

    def _use_entry_changed(self, event: Any) -> None:
        if self._allowed(event):
            self.sel.set_entry(np.asarray(self.entry.value) if self.use_entry.value else None)

    def _confirm(self, event: Any) -> None:
        t = self.sel.target
        if t is None:
            self.ctx.notify(event.client, "No target", "Click a slice plane to place the target first.", "yellow")
            return
        e = self.sel.entry
        self.ctx.submit(SetTarget(tuple(t), None if e is None else tuple(e)), event.client)

    # ------------------------------------------------------------------ model → widgets
    def update(self, s: Snapshot) -> None:
        why = gate(self.button, "SetTarget", s.state, "confirm to (re)set the target")
        if self.sel.target is None and why is None:
            self.button.disabled = True
            self.button.hint = "click a slice plane to place the target first"
        if self.sel.version != self._sel_version:
            self._sel_version = self.sel.version
            t, e = self.sel.target, self.sel.entry
            mode_label = _MODE_LABELS[self.sel.mode]
            if self.mode.value != mode_label:
                set_value(self.mode, mode_label)
            if t is not None and not np.allclose(self.target.value, t, atol=1e-3):
                set_value(self.target, (float(t[0]), float(t[1]), float(t[2])))
            if e is not None:
                if not self.use_entry.value:
                    set_value(self.use_entry, True)
                if not np.allclose(self.entry.value, e, atol=1e-3):
                    set_value(self.entry, (float(e[0]), float(e[1]), float(e[2])))
        key = (s.target.seq if s.target else None, self.sel.version)
        if key == self._key:
            return
        self._key = key
        rows = [("pending target", _fmt(self.sel.target)), ("pending entry", _fmt(self.sel.entry))]
        if s.target is not None:
            rows.append(("confirmed target", _fmt(s.target.target_patient)))
            rows.append(("confirmed entry", _fmt(s.target.entry_patient) if s.target.entry_patient else "auto"))
        self.info.content = card("Target", rows, accent="#ffa94d" if s.target else "#6e7681")
