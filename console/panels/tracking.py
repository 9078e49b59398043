"""Intra-op: start / pause / stop tracking, insert step, retract, re-plan; the latest estimate (frame time
stamp, latency, confidence, tip-to-target) and plots of tip-to-target distance and correction over time."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import viser
import viser.uplot as uplot

from console.ui.model import GROUP_NAMES, Snapshot
from console.worker import State
from console.worker.requests import InsertStep, PauseTracking, Replan, Retract, StartTracking, StopTracking

from .base import PanelContext, card, esc, gate


def _clock(t_unix_s: float) -> str:
    return time.strftime("%H:%M:%S", time.localtime(t_unix_s)) + f".{int((t_unix_s % 1) * 1000):03d}"


class TrackingPanel:
    def __init__(self, ctx: PanelContext) -> None:
        self.ctx = ctx
        gui = ctx.server.gui
        with gui.add_folder("Tracking"):
            self.start = gui.add_button("Start tracking", icon=viser.Icon.PLAYER_PLAY, color="green")
            self.pause = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE, color="yellow")
            self.stop = gui.add_button("Stop", icon=viser.Icon.PLAYER_STOP)
            self.ack = gui.add_html("<div id='ui-ack' style='font-size:11px;color:#8b949e'></div>")
        with gui.add_folder("Needle"):
            self.step_mm = gui.add_number("Step (mm)", 5.0, min=0.5, max=20.0, step=0.5)
            self.insert = gui.add_button("Insert step", icon=viser.Icon.ARROW_DOWN)
            self.retract_mm = gui.add_number("Retract (mm)", 10.0, min=1.0, max=40.0, step=1.0)
            self.retract = gui.add_button("Retract", icon=viser.Icon.ARROW_UP)
            self.replan = gui.add_button("Re-plan", icon=viser.Icon.REFRESH)
        with gui.add_folder("Live estimate"):
            self.info = gui.add_html("<div style='font-size:12px;color:#8b949e'>No estimate yet.</div>")
            self.frames = gui.add_html("")
            empty = (np.zeros(1), np.zeros(1))
            self.plot_dist = gui.add_uplot(
                empty, (uplot.Series(label="t (s)"),
                        uplot.Series(label="tip→target mm", stroke="#ffd43b", width=2)),
                title="Tip to target (mm)", aspect=2.2)
            self.plot_corr = gui.add_uplot(
                empty, (uplot.Series(label="t (s)"),
                        uplot.Series(label="correction mm", stroke="#74c0fc", width=2,
                                     points=uplot.Series_Points(show=True, size=5))),
                title="Correction (mm)", aspect=2.2)
        for b, make in ((self.start, lambda: StartTracking()), (self.pause, lambda: PauseTracking()),
                        (self.stop, lambda: StopTracking()),
                        (self.insert, lambda: InsertStep(depth_mm=float(self.step_mm.value))),
                        (self.retract, lambda: Retract(depth_mm=float(self.retract_mm.value))),
                        (self.replan, lambda: Replan())):
            b.on_click(self._sender(b, make))
        self._key: object = None
        self._plot_key: object = None
        self._frames_key: object = None
        self._moving = False
        """The robot was moving at the last refresh (the acknowledgement says the request waits for it)."""

    def _sender(self, button: viser.GuiButtonHandle, make: Any) -> Any:
        async def cb(event: Any) -> None:  # on viser's event loop: a queue put and one message, no blocking
            t_ms = 1000.0 * time.time()
            if self.ctx.submit(make(), event.client):
                # immediate acknowledgement in the browser, before the worker answers (data-t-server: when
                # the server got the click, unix ms, so a test can split the round trip). The worker takes
                # requests between pieces of work; a robot motion under way is finished first.
                wait = " · after the needle's current motion" if self._moving else ""
                self.ack.content = (f"<div id='ui-ack' data-ack='{esc(button.label)}' data-t-server='{t_ms:.1f}' "
                                    f"style='font-size:11px;color:#8b949e'>{esc(button.label)} requested "
                                    f"{_clock(time.time())}{wait}</div>")
                self.ctx.server.flush()  # out now, not at the end of viser's 1/60 s message window
        return cb

    def update(self, s: Snapshot) -> None:
        self._moving = bool(s.joints is not None and s.joints.moving)
        gate(self.start, "StartTracking", s.state)
        label = "Resume tracking" if s.state is State.PAUSED else "Start tracking"
        if self.start.label != label:
            self.start.label = label
        gate(self.pause, "PauseTracking", s.state)
        gate(self.stop, "StopTracking", s.state)
        gate(self.insert, "InsertStep", s.state)
        gate(self.retract, "Retract", s.state)
        gate(self.replan, "Replan", s.state)
        e = s.estimate
        key = (e.seq if e else None, s.correction.seq if s.correction else None, s.ended.seq if s.ended else None)
        if key != self._key:
            self._key = key
            if e is not None:
                reached = s.state is State.TARGET_REACHED
                rows = [("tip → target", f"<b style='color:{'#3fb950' if reached else '#ffd43b'}'>"
                                         f"{e.tip_to_target_mm:.1f} mm</b>"),
                        ("confidence", f"{e.confidence:.2f}"), ("movement", esc(e.movement)),
                        ("processing", f"{e.processing_ms:.0f} ms"),
                        ("update period", "—" if e.update_period_s is None else f"{e.update_period_s:.2f} s"),
                        ("tip LPS", "(" + ", ".join(f"{x:.1f}" for x in e.tip_patient) + ") mm"),
                        ("tip from", "odometer (mask ran on)" if e.tip_source == "kinematics" else
                         "image, learned offset" if e.tip_offset_source == "refiner" else "image, offset table")]
                if s.correction is not None:
                    rows.append(("last correction", esc(s.correction.action)))
                if s.ended is not None:
                    rows.append(("outcome", f"<b>{esc(s.ended.outcome)}</b>"))
                self.info.content = card("Needle estimate", rows, accent="#3fb950" if reached else "#ffd43b")
        fkey = tuple(sorted(s.frame_versions.items()))
        if fkey != self._frames_key:
            self._frames_key = fkey
            rows = []
            for g in sorted(s.frames):
                f = s.frames[g]
                lat = 1000.0 * (f.received_at_s - f.acquired_at_s)
                rows.append((GROUP_NAMES.get(g, f"group {g}"),
                             f"acq {_clock(f.acquired_at_s)} · latency {lat:.0f} ms"
                             + ("" if f.score is None else f" · score {f.score:.2f}")))
            if rows:
                self.frames.content = card("Frames", rows, accent="#74c0fc")
        pkey = (len(s.history_t_s), len(s.correction_t_s))
        if pkey != self._plot_key and s.history_t_s:
            self._plot_key = pkey
            t = np.asarray(s.history_t_s, dtype=np.float64)
            self.plot_dist.data = (t - t[0], np.asarray(s.history_tip_to_target_mm, dtype=np.float64))
            if s.correction_t_s:
                ct = np.asarray(s.correction_t_s, dtype=np.float64)
                self.plot_corr.data = (ct - t[0], np.asarray(s.correction_mm, dtype=np.float64))
