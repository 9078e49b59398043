"""Steps 2 and 3 of the guided pre-op flow: acquire the 3D volume (with progress) and register the robot
(fiducials found, per-fiducial residuals, RMS)."""

from __future__ import annotations

import viser

from console.ui.model import Snapshot
from console.worker.requests import AcquireVolume, Register

from .base import PanelContext, card, esc, gate, on_request, set_value


class VolumePanel:
    def __init__(self, ctx: PanelContext) -> None:
        self.ctx = ctx
        gui = ctx.server.gui
        with gui.add_folder("2 · Pre-op volume"):
            self.button = gui.add_button("Acquire volume", icon=viser.Icon.SCAN)
            self.progress = gui.add_progress_bar(0.0, animated=False)
            self.info = gui.add_html("<div style='color:#8b949e;font-size:12px'>No volume yet.</div>")
        on_request(self.button, ctx, lambda: AcquireVolume())
        self._key: object = None

    def update(self, s: Snapshot) -> None:
        gate(self.button, "AcquireVolume", s.state, "acquire again to replace the volume")
        p = s.progress.get("volume") or s.progress.get("AcquireVolume")
        frac = 100.0 * p.fraction if p is not None else (100.0 if s.volume is not None else 0.0)
        if abs(self.progress.value - frac) > 0.5:
            set_value(self.progress, frac)
        key = (s.volume_version, p.seq if p else None)
        if key == self._key:
            return
        self._key = key
        if s.volume is not None:
            v = s.volume
            sp = " × ".join(f"{x:.2f}" for x in v.spacing)
            self.info.content = card("Volume", [("size [k,j,i]", esc(tuple(v.array.shape))),
                                                ("spacing (i,j,k)", f"{sp} mm"),
                                                ("orientation", esc(v.orientation))], accent="#3fb950")
        elif p is not None:
            self.info.content = (f"<div style='font-size:12px;color:#c9d1d9'>Acquiring… {100 * p.fraction:.0f} %"
                                 f" {esc(p.message)}</div>")


class RegistrationPanel:
    def __init__(self, ctx: PanelContext) -> None:
        self.ctx = ctx
        gui = ctx.server.gui
        with gui.add_folder("3 · Registration"):
            self.max_rms = gui.add_number("Max RMS (mm)", 1.0, min=0.1, max=5.0, step=0.1)
            self.button = gui.add_button("Register robot", icon=viser.Icon.TARGET)
            self.info = gui.add_html("<div style='color:#8b949e;font-size:12px'>Not registered.</div>")
        on_request(self.button, ctx, lambda: Register(max_rms_mm=float(self.max_rms.value)))
        self._seq = -1

    def update(self, s: Snapshot) -> None:
        gate(self.button, "Register", s.state, "register again to replace T_patient_robot")
        r = s.registration
        if r is None or r.seq == self._seq:
            return
        self._seq = r.seq
        rows = [(f"fiducial {n + 1}", f"{res:.2f} mm") for n, res in enumerate(r.residuals_mm)]
        ok = r.rms_mm <= float(self.max_rms.value)
        rows.append(("RMS", f"<b style='color:{'#3fb950' if ok else '#f85149'}'>{r.rms_mm:.2f} mm</b>"))
        self.info.content = card(f"{len(r.fiducials_patient)} fiducials found", rows,
                                 accent="#3fb950" if ok else "#f85149")
