"""Steps 5–7: plan (IK and reachability, with the reason when not reachable), move the robot to the plan,
and the initial 10 mm insertion."""

from __future__ import annotations

import numpy as np
import viser

from console.ui.model import Snapshot
from console.worker.requests import InitialInsert, Move, Plan

from .base import PanelContext, card, esc, gate, on_request


class PlanPanel:
    def __init__(self, ctx: PanelContext) -> None:
        self.ctx = ctx
        gui = ctx.server.gui
        with gui.add_folder("5 · Plan"):
            self.plan = gui.add_button("Plan trajectory", icon=viser.Icon.ROUTE)
            self.info = gui.add_html("<div style='font-size:12px;color:#8b949e'>No plan yet.</div>")
        with gui.add_folder("6 · Move robot"):
            self.move = gui.add_button("Move robot", icon=viser.Icon.ARROWS_MOVE)
        with gui.add_folder("7 · Initial insertion"):
            self.depth = gui.add_number("Initial depth (mm)", 10.0, min=1.0, max=20.0, step=0.5)
            self.insert = gui.add_button("Insert 10 mm", icon=viser.Icon.NEEDLE)
        on_request(self.plan, ctx, lambda: Plan())
        on_request(self.move, ctx, lambda: Move())
        on_request(self.insert, ctx, lambda: InitialInsert(depth_mm=float(self.depth.value)))
        self._seq = -1

    def update(self, s: Snapshot) -> None:
        gate(self.plan, "Plan", s.state, "plan again after changing the target")
        gate(self.move, "Move", s.state)
        gate(self.insert, "InitialInsert", s.state)
        label = f"Insert {float(self.depth.value):g} mm"
        if self.insert.label != label:
            self.insert.label = label
        p = s.plan
        if p is None:
            if self._seq != 0:
                self._seq = 0
                self.info.content = "<div style='font-size:12px;color:#8b949e'>No plan yet.</div>"
            return
        if p.seq == self._seq:
            return
        self._seq = p.seq
        depth = float(np.linalg.norm(np.asarray(p.target_patient) - np.asarray(p.entry_patient)))
        if p.reachable:
            rows = [("reachable", "<b style='color:#3fb950'>yes</b>"), ("depth", f"{depth:.1f} mm"),
                    ("joint set-point", esc(p.q_steps) + " steps"),
                    ("rounding error", f"{p.rounding_error_mm:.2f} mm"),
                    ("entry", "(" + ", ".join(f"{x:.1f}" for x in p.entry_patient) + ") mm")]
            self.info.content = card("Plan", rows, accent="#3fb950")
        else:
            self.info.content = card("Plan", [("reachable", "<b style='color:#f85149'>NO</b>"),
                                              ("reason", esc(p.reason))], accent="#f85149")
