"""What the 3D view shows: the pre-op slice positions (sliders), layer visibility, and the measuring tool
(pick mode "Measure": two clicks on any slice plane give the distance in mm)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import viser

from console.ui.mpr import PLANES, PlaneName
from console.ui.selection import Selection

from .base import PanelContext, card, set_value


class DisplayPanel:
    LAYERS = (("preop", "Pre-op planes", True), ("body", "Skin surface", True), ("lesion", "Lesion surface", True),
              ("live", "Live slices in 3D", True), ("kinematic", "Kinematic needle", True),
              ("estimate", "Estimated needle", True), ("plan", "Planned trajectory", True))

    def __init__(self, ctx: PanelContext, selection: Selection) -> None:
        self.ctx = ctx
        self.sel = selection
        gui = ctx.server.gui
        with gui.add_folder("Pre-op slice positions"):
            self.index = {p: gui.add_slider(p.capitalize(), 0, 1, 1, 0, disabled=True) for p in PLANES}
            self.follow = gui.add_checkbox("Planes follow the pick", True)
        with gui.add_folder("Layers"):
            self.layers = {k: gui.add_checkbox(label, init) for k, label, init in self.LAYERS}
        with gui.add_folder("Measure"):
            gui.add_html("<div style='font-size:12px;color:#8b949e'>Set <b>Click sets → Measure</b> (or press M), "
                         "then click two points on any slice plane.</div>")
            self.measure_info = gui.add_html(card("Distance", [("points", "0"), ("distance", "—")]))
            self.clear = gui.add_button("Clear measurement", icon=viser.Icon.RULER)
        self.clear.on_click(lambda _e: self.sel.clear_measure())
        self._measure_version = -1
        self.version = 0
        """Bumped whenever a display setting changes (the app re-renders on it)."""
        for sl in self.index.values():
            sl.on_update(self._changed)
        for cb in (*self.layers.values(), self.follow):
            cb.on_update(self._changed)

    def _changed(self, _event: Any) -> None:
        self.version += 1

    def set_volume_extent(self, counts: Mapping[PlaneName, int], centre_index: Mapping[PlaneName, int]) -> None:
        for p, n in counts.items():
            s = self.index[p]
            s.max = max(n - 1, 1)
            set_value(s, int(centre_index[p]))
            s.disabled = False

    def show(self, layer: str) -> bool:
        return bool(self.layers[layer].value)

    def update_measure(self) -> None:
        if self.sel.version == self._measure_version:
            return
        self._measure_version = self.sel.version
        m = self.sel.measure
        d = self.sel.measured_mm()
        self.measure_info.content = card("Distance", [("points", str(len(m))),
                                                      ("distance", "—" if d is None else f"<b>{d:.1f} mm</b>")],
                                         accent="#74c0fc")
