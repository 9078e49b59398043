"""The 2D views (left panel): the live tracking slices (two cross-sections and the refined oblique slice,
with masks, entry, tip and axis as in the paper's Fig. 13) and the pre-op orthogonal planes. Each view has
its own window/level. The app renders the images; this panel owns the image widgets and the sliders."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import viser

from console.ui.overlays import blank_view

from .base import set_value

LIVE_VIEWS: tuple[tuple[str, str], ...] = (("live0", "Entry cross-section (group 0)"),
                                           ("live1", "Tip cross-section (group 1)"),
                                           ("live2", "Refined oblique (group 2)"))
PREOP_VIEWS: tuple[tuple[str, str], ...] = (("axial", "Axial"), ("coronal", "Coronal"), ("sagittal", "Sagittal"))


@dataclass
class View2D:
    key: str
    image: viser.GuiImageHandle
    window: viser.GuiSliderHandle[float]
    level: viser.GuiSliderHandle[float]
    ranged: bool = False
    """True once the sliders' range has been set from data."""

    def wl(self) -> tuple[float, float]:
        return float(self.window.value), float(self.level.value)

    def set_range(self, window: float, level: float, span: float) -> None:
        """Slider limits from the data (``span`` = the data's robust range) and a starting window/level."""
        span = max(span, 1e-6)
        step = float(10 ** np.floor(np.log10(span / 200.0)))
        self.window.min, self.window.max, self.window.step = step, 2.0 * span, step
        self.level.min, self.level.max, self.level.step = -0.25 * span, 1.25 * span, step
        set_value(self.window, round(window / step) * step)
        set_value(self.level, round(level / step) * step)
        self.ranged = True


class SlicesPanel:
    """A docked panel with a "Live" and a "Pre-op" tab of 2D views."""

    def __init__(self, server: viser.ViserServer) -> None:
        gui = server.gui
        self.panel = gui.add_panel()
        self.views: dict[str, View2D] = {}
        with self.panel.add_tab("Pre-op planes", viser.Icon.LAYERS_INTERSECT):
            for key, label in PREOP_VIEWS:
                self.views[key] = self._view(gui, key, label)
        with self.panel.add_tab("Live slices", viser.Icon.ACTIVITY):
            for key, label in LIVE_VIEWS:
                self.views[key] = self._view(gui, key, label)
        self.panel.dock_left()
        self.panel.set_width(400)

    @staticmethod
    def _view(gui: viser.GuiApi, key: str, label: str) -> View2D:
        img = gui.add_image(blank_view(f"{label}: no image yet", (192, 384)), label=label, format="jpeg")
        with gui.add_folder(f"W/L · {label.split(' (')[0]}", expand_by_default=False):
            w = gui.add_slider("Window", 1.0, 1000.0, 1.0, 500.0)
            lv = gui.add_slider("Level", 0.0, 1000.0, 1.0, 250.0)
        return View2D(key, img, w, lv)
