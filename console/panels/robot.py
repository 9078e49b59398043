"""The robot's live joint state (steps per joint, moving, pneumatic supply)."""

from __future__ import annotations

from console.ui.model import Snapshot

from .base import PanelContext, card, esc


class RobotPanel:
    def __init__(self, ctx: PanelContext) -> None:
        gui = ctx.server.gui
        with gui.add_folder("Robot"):
            self.info = gui.add_html("<div style='font-size:12px;color:#8b949e'>No joint state yet.</div>")
        self._seq = -1

    def update(self, s: Snapshot) -> None:
        j = s.joints
        if j is None or j.seq == self._seq:
            return
        self._seq = j.seq
        rows = [(f"joint {n + 1}", f"{q} steps") for n, q in enumerate(j.q_steps)]
        rows.append(("moving", "<b style='color:#d29922'>yes</b>" if j.moving else "no"))
        low = j.supply_min_kPa
        if low is not None and j.supply_kPa < low:
            rows.append(("supply", f"<b style='color:#f85149'>{j.supply_kPa:.0f} kPa: LOW</b> (no motion below "
                                   f"{low:.0f} kPa)"))
        else:
            rows.append(("supply", f"{j.supply_kPa:.0f} kPa"))
        depth = j.insertion_mm
        if depth is not None:
            rows.append(("insertion", f"{float(depth):.1f} mm"))
        self.info.content = card("Joint state", rows, accent="#d29922" if j.moving else "#3fb950") + (
            f"<div style='display:none' class='joint-seq'>{esc(j.seq)}</div>")
