"""Scenario faults, injected into the SIMULATED suite through the simulators' own fault channels.

Simulator-side only: the scanner's ``simulation/injectFault`` service and the simulated controller's in-process
stepper bank. The procedure under test never calls these; it has to notice the fault from what a real scanner
or robot would show it (missing frames, a silent link, needle images that disagree with the kinematics).
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import httpx

from tracker_core.scanner.tls import client_ssl_context

from .scenario import FaultSpec
from .worker import events as ev

log = logging.getLogger(__name__)


class FaultInjector:
    """Worker subscriber: fires each fault once, when its trigger (update count or state) is met; an ``in_motion``
    fault is then armed and fires at the next motion's start (the worker's JointState event with ``moving``)."""

    def __init__(self, sim: Any, faults: tuple[FaultSpec, ...]) -> None:
        self.sim = sim
        self.pending = list(faults)
        self.fired: list[FaultSpec] = []
        self.n_updates = 0
        self.armed: list[FaultSpec] = []
        self._lock = threading.Lock()

    def __call__(self, event: ev.Event) -> None:
        if isinstance(event, ev.NeedleEstimate):
            self.n_updates += 1
        state = event.new if isinstance(event, ev.StateChanged) else None
        with self._lock:
            due = [f for f in self.pending if (f.after_update is not None and self.n_updates >= f.after_update
                                               and isinstance(event, ev.NeedleEstimate | ev.StateChanged))
                   or (f.after_state is not None and state == f.after_state)]
            for f in due:
                self.pending.remove(f)
            if isinstance(event, ev.JointState) and event.moving:
                due = [f for f in due if not f.in_motion] + self.armed
                self.armed = []
            else:
                self.armed += [f for f in due if f.in_motion]
                due = [f for f in due if not f.in_motion]
        for f in due:
            log.info("injecting simulated fault %s %s", f.kind, f.params)
            self.inject(f)
            self.fired.append(f)

    def inject(self, f: FaultSpec) -> None:
        p = f.params
        if f.kind in ("scanner_disconnect", "drop_frames"):
            body: dict[str, Any] = {"kind": "disconnect" if f.kind == "scanner_disconnect" else "dropFrames"}
            if f.kind == "drop_frames":
                body["count"] = int(p.get("count", 30))
            if "refuse_s" in p:
                body["refuse_s"] = float(p["refuse_s"])
            scanner = self.sim.scanner
            r = httpx.post(f"{scanner.base_url}/SRC/v2/product/simulation/injectFault", json=body,
                           verify=client_ssl_context(scanner.cert_path), timeout=5.0).json()
            if not r.get("result", {}).get("success"):
                raise RuntimeError(f"simulated scanner refused fault {body}: {r}")
            return
        robot = self.sim.robot
        if robot is None:
            raise RuntimeError(f"fault {f.kind} needs the simulated robot controller")
        names = robot.robot.joint_names
        if f.kind == "skip":
            robot.bank.inject_skip(names.index(str(p.get("joint", "yaw"))), int(p.get("steps", 4)))
        elif f.kind == "pressure_drop":
            import time

            joints = p.get("joints")
            idx = None if joints is None else [names.index(str(j)) for j in joints]
            robot.bank.pressure_drop(float(p.get("supply_kPa", 0.0)), float(p.get("duration_s", 1.0)),
                                     time.monotonic(), idx)
        elif f.kind == "robot_disconnect":
            robot.go_silent(float(p.get("duration_s", 30.0)))
        else:
            raise ValueError(f"unknown fault kind {f.kind!r}")
