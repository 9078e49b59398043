"""Simulated Sunram7-like robot controller: an OpenIGTLink SERVER speaking /work/shared/robot-igtl.md.

It runs the workflow states, drives pneumatic steppers that lose steps (:mod:`robot_link.stepper`),
keeps the real and the believed positions apart, streams ``JOINT_STATE`` and ``CURRENT_POSITION`` at
10 Hz, and answers the simulator-only ``SIM_<id>`` injection and truth requests. In process,
:meth:`SimController.truth` gives the same ground truth (real needle, real placement) to a simulated
scanner. Binds 127.0.0.1; port 0 picks a free port (``.port`` tells which).

Run standalone: ``python -m robot_link.sim_controller --port 18944``.
"""

from __future__ import annotations

import argparse
import json
import logging
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyigtl

from tracker_core.geometry import FloatArray, TransformError, check_transform, invert_transform, transform_points

from .igtl_wire import (
    COMMAND_TYPES,
    DEFAULT_PORT,
    STATES,
    ConnectionClosed,
    IncomingMessage,
    WireError,
    json_message,
    message_text,
    orthonormalize,
    pack,
    read_message,
    split_device_name,
    string_message,
    transform_message,
)
from .kinematics import SerialNeedleRobot
from .model_config import DEFAULT_ROBOT_CONFIG, load_robot_config
from .sim_world import Truth
from .stepper import StepperBank

log = logging.getLogger(__name__)

#: Allowed workflow transitions (target state → states it may be entered from). START_UP, STOP and
#: EMERGENCY may be entered from anywhere, and START_UP is the only way out of EMERGENCY.
TRANSITIONS: dict[str, frozenset[str]] = {
    "CALIBRATION": frozenset({"START_UP", "CALIBRATION", "PLANNING", "TARGETING", "MANUAL", "STOP"}),
    "PLANNING": frozenset({"CALIBRATION", "PLANNING", "TARGETING", "MOVE_TO_TARGET", "MANUAL", "STOP"}),
    "TARGETING": frozenset({"PLANNING", "TARGETING", "MOVE_TO_TARGET", "MANUAL", "STOP"}),
    "MOVE_TO_TARGET": frozenset({"TARGETING", "MOVE_TO_TARGET"}),
    "MANUAL": frozenset({"START_UP", "CALIBRATION", "PLANNING", "TARGETING", "MOVE_TO_TARGET", "MANUAL", "STOP"}),
}
MOTION_STATES = frozenset({"MOVE_TO_TARGET", "MANUAL"})
#: A CLB_ matrix further than this from orthonormal is refused (float32 bodies are re-orthonormalised).
RIGID_TOL = 1e-3
LISTEN_ONLY = "another client is in control; this one may only listen"


@dataclass
class SimControllerConfig:
    """Settings of one simulated controller (None: take the value from the robot TOML)."""

    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    robot_config: Path = DEFAULT_ROBOT_CONFIG
    #: Ground-truth placement of the robot in the patient frame (default: the TOML's [sim] placement).
    T_patient_robot: FloatArray | None = None
    step_rate_loaded_hz: float | None = None
    step_rate_unloaded_hz: float | None = None
    #: Per-step loss probability at nominal supply (default: the TOML's, 0).
    skip_prob_at_nominal: float | None = None
    #: Motion tick (s) and stream period of JOINT_STATE / CURRENT_POSITION (s; the contract says 10 Hz).
    tick_s: float = 0.01
    stream_period_s: float = 0.1
    seed: int = 0
    #: PLANNING is refused with notRegistered until a CLB_ registration arrived.
    require_registration: bool = True
    #: Start pose (steps); default all zeros (home).
    initial_steps: list[int] | None = None


@dataclass(eq=False)
class _Conn:
    sock: socket.socket
    addr: Any
    controlling: bool
    send_lock: threading.Lock = field(default_factory=threading.Lock)
    alive: bool = True

    def send(self, data: bytes) -> None:
        if not self.alive:
            return
        try:
            with self.send_lock:
                self.sock.sendall(data)
        except OSError:
            self.alive = False


class SimController:
    """The simulated controller server. Use as a context manager or call :meth:`start` / :meth:`stop`."""

    def __init__(self, config: SimControllerConfig | None = None) -> None:
        self.config = config or SimControllerConfig()
        cfg = self.config
        self.model_config = load_robot_config(cfg.robot_config)
        self.robot = SerialNeedleRobot(self.model_config)
        st = self.model_config.stepper
        self.bank = StepperBank(
            self.model_config.joints, st,
            step_rate_loaded_hz=cfg.step_rate_loaded_hz or st.step_rate_loaded_hz,
            step_rate_unloaded_hz=cfg.step_rate_unloaded_hz or st.step_rate_unloaded_hz,
            skip_prob_at_nominal=cfg.skip_prob_at_nominal, seed=cfg.seed,
        )
        if cfg.initial_steps is not None:
            viol = self.robot.step_violations(cfg.initial_steps)
            if viol:
                raise ValueError(f"SimControllerConfig.initial_steps: {'; '.join(map(str, viol))}")
            self.bank.rereference(cfg.initial_steps)
            for j in self.bank.joints:
                j.real = j.believed
        T_pr = cfg.T_patient_robot if cfg.T_patient_robot is not None else self.model_config.sim_T_patient_robot
        self.T_patient_robot_true = check_transform(T_pr, "SimControllerConfig.T_patient_robot")
        self._lock = threading.RLock()
        self._state = "START_UP"
        self._T_robot_patient: FloatArray | None = None  # registration received via CLB_
        self._target_steps: np.ndarray | None = None
        self._needle_log: list[tuple[float, FloatArray]] = []
        self._conns: list[_Conn] = []
        self._silent_until = 0.0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._server: socket.socket | None = None
        self._was_moving = False
        self._close_after = False
        self.port = cfg.port

    # ----- lifecycle ------------------------------------------------------------------------------
    def start(self) -> SimController:
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((self.config.host, self.config.port))
        srv.listen(4)
        srv.settimeout(0.1)
        self._server = srv
        self.port = int(srv.getsockname()[1])
        for target, name in ((self._accept_loop, "accept"), (self._tick_loop, "tick")):
            t = threading.Thread(target=target, name=f"sim-controller-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            self._close_conn(c)
        if self._server is not None:
            self._server.close()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)

    def __enter__(self) -> SimController:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ----- in-process views -----------------------------------------------------------------------
    @property
    def state(self) -> str:
        with self._lock:
            return self._state

    def go_silent(self, duration_s: float) -> None:
        """Simulator only, in process: send nothing and answer nothing for ``duration_s`` (as ``SIM_``
        ``{"inject": "disconnect"}`` does over the wire)."""
        if not (np.isfinite(duration_s) and duration_s > 0):
            raise ValueError(f"duration_s must be > 0, got {duration_s}")
        self._silent_until = time.monotonic() + float(duration_s)

    def truth(self) -> Truth:
        """Thread-safe snapshot of the ground truth (real needle, placement, fiducials), patient mm."""
        with self._lock:
            q_real = list(self.bank.real)
            q_bel = list(self.bank.believed)
        T_rg = self.robot.guide_pose_steps(q_real)
        tip_r = self.robot.needle_tip_steps(q_real)
        T_pr = self.T_patient_robot_true
        return Truth(
            q_real=tuple(q_real), q_believed=tuple(q_bel), T_patient_robot=T_pr.copy(),
            T_patient_guide=T_pr @ T_rg, tip_patient_mm=transform_points(T_pr, tip_r),
            fiducials_patient_mm=transform_points(T_pr, self.model_config.fiducials_robot_mm), t=time.time(),
        )

    @property
    def needle_log(self) -> list[tuple[float, FloatArray]]:
        """NPOS_ poses received (unix time, 4×4), for the controller's own log."""
        with self._lock:
            return list(self._needle_log)

    # ----- threads --------------------------------------------------------------------------------
    def _accept_loop(self) -> None:
        assert self._server is not None
        while not self._stop.is_set():
            try:
                sock, addr = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                controlling = not any(c.controlling and c.alive for c in self._conns)
                conn = _Conn(sock, addr, controlling)
                self._conns.append(conn)
                if not controlling:
                    conn.send(pack(self._status_msg(False, "busy", LISTEN_ONLY)))
            t = threading.Thread(target=self._conn_loop, args=(conn,), name="sim-controller-conn", daemon=True)
            t.start()
            self._threads.append(t)

    def _close_conn(self, c: _Conn) -> None:
        c.alive = False
        try:
            c.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        c.sock.close()
        with self._lock:
            if c in self._conns:
                self._conns.remove(c)

    def _conn_loop(self, conn: _Conn) -> None:
        while not self._stop.is_set() and conn.alive:
            try:
                msg = read_message(conn.sock)
            except (ConnectionClosed, OSError):
                break
            except WireError as exc:
                log.warning("sim controller: dropping connection %s: %s", conn.addr, exc)
                break
            with self._lock:
                if time.monotonic() < self._silent_until:
                    continue  # the link is dead both ways while "disconnected"
                try:
                    out, broadcast_status = self._handle(conn, msg)
                except Exception:  # a bug must not kill the server silently
                    log.exception("sim controller: error handling %s", getattr(msg, "device_name", "?"))
                    out, broadcast_status = [self._status_msg(False, "unknownCommand", "internal error")], False
                conn.send(pack(*out))
                if broadcast_status:
                    st = pack(self._status_msg(True, None, "state changed by another client"))
                    for c in self._conns:
                        if c is not conn:
                            c.send(st)
                if self._close_after:
                    self._close_after = False
                    for c in list(self._conns):
                        self._close_conn(c)
        self._close_conn(conn)

    def _tick_loop(self) -> None:
        dt = self.config.tick_s
        next_stream = time.monotonic()
        last = time.monotonic()
        while not self._stop.wait(dt):
            now_m = time.monotonic()
            with self._lock:
                self.bank.tick(now_m - last, now_m)
                last = now_m
                moving = self.bank.moving
                silent = now_m < self._silent_until
                out: list[pyigtl.MessageBase] = []
                if self._was_moving and not moving:
                    out.append(self._status_msg(True, None, "motion finished"))
                self._was_moving = moving
                if now_m >= next_stream:
                    # Fixed schedule (10 Hz on average); after a stall, restart from now.
                    next_stream += self.config.stream_period_s
                    if next_stream < now_m:
                        next_stream = now_m + self.config.stream_period_s
                    out.extend(self._stream_msgs())
                if out and not silent:
                    data = pack(*out)
                    for c in self._conns:
                        c.send(data)

    # ----- messages -------------------------------------------------------------------------------
    @property
    def _frame(self) -> str:
        return "patient" if self._T_robot_patient is not None else "robot"

    def _status_msg(self, ok: bool, reason: str | None, detail: str = "", device: str | None = None) -> Any:
        return json_message("STATUS", {
            "state": self._state, "ok": ok, "reason": reason, "frame": self._frame,
            "moving": self.bank.moving, "detail": detail, "device": device,
        })

    def _to_wire_frame(self, T_robot_x: FloatArray) -> FloatArray:
        if self._T_robot_patient is None:
            return T_robot_x
        out: FloatArray = invert_transform(self._T_robot_patient) @ T_robot_x
        return out

    def _stream_msgs(self) -> list[Any]:
        q = self.bank.believed
        js = json_message("JOINT_STATE", {
            "q": q, "unit": "steps", "moving": self.bank.moving,
            "supply_kPa": self.bank.supply_kPa(time.monotonic()), "t": time.time(),
        })
        T = self._to_wire_frame(self.robot.guide_pose_steps(q))
        return [js, transform_message("CURRENT_POSITION", T)]

    def _handle(self, conn: _Conn, msg: IncomingMessage) -> tuple[list[Any], bool]:
        """Answer one message: (messages to the sender, whether listeners must see the new STATUS)."""
        name = msg.device_name
        prefix, ident = split_device_name(name)
        out: list[Any] = []
        if ident is not None:
            out.append(string_message(f"ACK_{ident}", message_text(msg)))

        def refuse(reason: str, detail: str) -> tuple[list[Any], bool]:
            out.append(self._status_msg(False, reason, detail, name))
            return out, False

        if ident is None or prefix not in COMMAND_TYPES:
            return refuse("unknownCommand", f"unknown device name {name!r}")
        mtype = msg.message_type
        if mtype != COMMAND_TYPES[prefix]:
            return refuse("unknownCommand", f"{prefix}_ must be a {COMMAND_TYPES[prefix]} message, got {mtype}")
        if prefix == "SIM":
            return self._handle_sim(name, str(msg.string), out)  # type: ignore[union-attr]
        if not conn.controlling:
            return refuse("busy", LISTEN_ONLY)
        if prefix == "NPOS":
            self._needle_log.append((time.time(), orthonormalize(msg.matrix)))  # type: ignore[union-attr]
            out.append(self._status_msg(True, None, "needle pose logged", name))
            return out, False
        if self._state == "EMERGENCY" and not (
            prefix == "CMD" and str(msg.string).strip() in ("START_UP", "EMERGENCY")  # type: ignore[union-attr]
        ):
            return refuse("emergency", "EMERGENCY holds until CMD START_UP")
        if prefix == "CMD":
            return self._handle_cmd(name, str(msg.string).strip(), out)  # type: ignore[union-attr]
        if prefix in ("CLB", "TGT"):
            T_raw = np.asarray(msg.matrix, dtype=np.float64)  # type: ignore[union-attr]
            try:
                T = check_transform(orthonormalize(T_raw), f"{prefix}_ body")
                if float(np.max(np.abs(T_raw - T))) > RIGID_TOL * max(1.0, float(np.max(np.abs(T_raw[:3, 3])))):
                    raise TransformError(f"{prefix}_ body is not a rigid transform")
            except TransformError as exc:
                return refuse("unknownCommand", str(exc))
            return (self._handle_clb if prefix == "CLB" else self._handle_tgt)(name, T, out)
        try:
            body = json.loads(str(msg.string))  # type: ignore[union-attr]
            if not isinstance(body, dict):
                raise ValueError("body must be a JSON object")
        except ValueError as exc:
            return refuse("unknownCommand", f"{prefix}_ body is not valid JSON: {exc}")
        if prefix in ("JOINTS", "REREF"):
            return self._handle_joints(name, prefix, body, out)
        return self._handle_insert(name, body, out)

    def _state_change(self, new: str) -> None:
        self._state = new

    def _handle_cmd(self, name: str, body: str, out: list[Any]) -> tuple[list[Any], bool]:
        if body not in STATES:
            out.append(self._status_msg(False, "unknownCommand", f"unknown state {body!r}", name))
            return out, False
        cur = self._state
        if body in ("EMERGENCY", "STOP"):
            self.bank.stop()
        elif body == "START_UP":
            if self.bank.moving:
                self.bank.stop()
        else:
            if cur not in TRANSITIONS[body]:
                out.append(self._status_msg(False, "wrongState", f"cannot go from {cur} to {body}", name))
                return out, False
            if self.bank.moving and body != cur:
                out.append(self._status_msg(False, "busy", "the robot is moving; STOP first", name))
                return out, False
            if body == "PLANNING" and self.config.require_registration and self._T_robot_patient is None:
                out.append(self._status_msg(False, "notRegistered", "send CLB_ in CALIBRATION first", name))
                return out, False
            if body == "MOVE_TO_TARGET":
                if self._target_steps is None:
                    out.append(self._status_msg(False, "wrongState", "no reachable target accepted (TGT_)", name))
                    return out, False
                sp = self._target_steps.copy()
                sp[-1] = self.bank.believed[-1]  # position the guide; the needle goes in with INSERT_
                self.bank.set_setpoints(sp)
        changed = body != cur
        self._state_change(body)
        out.append(self._status_msg(True, None, f"{cur} -> {body}", name))
        return out, changed

    def _handle_clb(self, name: str, T: FloatArray, out: list[Any]) -> tuple[list[Any], bool]:
        if self._state != "CALIBRATION":
            out.append(self._status_msg(False, "wrongState", f"CLB_ only in CALIBRATION, not {self._state}", name))
            return out, False
        self._T_robot_patient = T
        out.append(self._status_msg(True, None, "registration set; transforms are now in the patient frame", name))
        return out, False

    def _handle_tgt(self, name: str, T: FloatArray, out: list[Any]) -> tuple[list[Any], bool]:
        if self._state != "TARGETING":
            out.append(self._status_msg(False, "wrongState", f"TGT_ only in TARGETING, not {self._state}", name))
            return out, False
        T_robot_target = T if self._T_robot_patient is None else self._T_robot_patient @ T
        ik = self.robot.solve(T_robot_target[:3, 3], direction_robot=T_robot_target[:3, 2])
        reach = np.eye(4)
        q = self.robot.from_steps(ik.steps)
        T_g = self.robot.guide_pose(q)
        reach[:3, :3] = T_g[:3, :3]
        reach[:3, 3] = self.robot.needle_tip(q)
        out.append(transform_message("REACHABLE_TARGET", self._to_wire_frame(reach)))
        if not ik.reachable:
            out.append(self._status_msg(False, "unreachable", ik.reason, name))
            return out, False
        self._target_steps = ik.steps.copy()
        out.append(self._status_msg(
            True, None, f"target accepted; insertion {q[-1]:.2f} mm; rounding {ik.rounding_error_mm:.3f} mm", name))
        return out, False

    def _parse_steps(self, body: dict[str, Any], prefix: str) -> tuple[list[int] | None, str, str]:
        if body.get("unit") != "steps":
            return None, "unknownCommand", f"{prefix}_ unit must be 'steps', got {body.get('unit')!r}"
        q = body.get("q")
        if not isinstance(q, list) or len(q) != self.robot.n:
            names = self.robot.joint_names
            return None, "unknownCommand", f"{prefix}_ q must be a list of {self.robot.n} whole steps {names}"
        if not all(isinstance(v, int | float) and not isinstance(v, bool) and float(v).is_integer() for v in q):
            return None, "unknownCommand", f"{prefix}_ q must hold whole steps, got {q}"
        steps = [int(v) for v in q]
        viol = self.robot.step_violations(steps)
        if viol:
            return None, "outOfLimits", "; ".join(map(str, viol))
        return steps, "", ""

    def _handle_joints(self, name: str, prefix: str, body: dict[str, Any], out: list[Any]) -> tuple[list[Any], bool]:
        if prefix == "JOINTS" and self._state not in MOTION_STATES:
            why = f"JOINTS_ only in MOVE_TO_TARGET or MANUAL, not {self._state}"
            out.append(self._status_msg(False, "wrongState", why, name))
            return out, False
        steps, reason, detail = self._parse_steps(body, prefix)
        if steps is None:
            out.append(self._status_msg(False, reason, detail, name))
            return out, False
        if self.bank.moving:
            out.append(self._status_msg(False, "busy", "the robot is moving", name))
            return out, False
        if prefix == "JOINTS":
            self.bank.set_setpoints(steps)
            out.append(self._status_msg(True, None, "moving to set-points", name))
        else:
            self.bank.rereference(steps)
            out.append(self._status_msg(True, None, "re-referenced: counts set, no motion", name))
        return out, False

    def _handle_insert(self, name: str, body: dict[str, Any], out: list[Any]) -> tuple[list[Any], bool]:
        if self._state not in MOTION_STATES:
            why = f"INSERT_ only in MOVE_TO_TARGET or MANUAL, not {self._state}"
            out.append(self._status_msg(False, "wrongState", why, name))
            return out, False
        d = body.get("depth_mm")
        if not isinstance(d, int | float) or isinstance(d, bool) or not np.isfinite(d):
            out.append(self._status_msg(False, "unknownCommand", f"INSERT_ depth_mm must be a number, got {d!r}", name))
            return out, False
        if self.bank.moving:
            out.append(self._status_msg(False, "busy", "the robot is moving", name))
            return out, False
        ins = self.robot.joints[-1]
        sp = list(self.bank.believed)
        sp[-1] += round(float(d) / ins.step)
        viol = self.robot.step_violations(sp)
        if viol:
            out.append(self._status_msg(False, "outOfLimits", "; ".join(map(str, viol)), name))
            return out, False
        self.bank.set_setpoints(sp)
        out.append(self._status_msg(True, None, f"inserting {d:+.2f} mm", name))
        return out, False

    def _joint_index(self, v: Any) -> int:
        if isinstance(v, str) and v in self.robot.joint_names:
            return self.robot.joint_names.index(v)
        if isinstance(v, int) and not isinstance(v, bool) and 0 <= v < self.robot.n:
            return v
        raise ValueError(f"unknown joint {v!r}; joints are {self.robot.joint_names}")

    def _handle_sim(self, name: str, text: str, out: list[Any]) -> tuple[list[Any], bool]:
        try:
            body = json.loads(text)
            if not isinstance(body, dict):
                raise ValueError("body must be a JSON object")
            if body.get("truth") is True:
                out.append(json_message("TRUTH", self.truth().to_json()))
                out.append(self._status_msg(True, None, "truth sent", name))
                return out, False
            kind = body.get("inject")
            now = time.monotonic()
            if kind == "skip":
                j = self._joint_index(body.get("joint", 0))
                n = body.get("steps", 1)
                if not isinstance(n, int) or isinstance(n, bool) or n < 1:
                    raise ValueError(f"steps must be a positive integer, got {n!r}")
                self.bank.inject_skip(j, n)
                detail = f"next {n} step(s) of {self.robot.joint_names[j]} will be lost"
            elif kind == "pressureDrop":
                p = float(body.get("supply_kPa", 0.0))
                dur = float(body.get("duration_s", 1.0))
                if not (np.isfinite(p) and p >= 0 and np.isfinite(dur) and dur > 0):
                    raise ValueError(f"supply_kPa must be >= 0 and duration_s > 0, got {p}, {dur}")
                joints = body.get("joints")
                idx = None if joints is None else [self._joint_index(v) for v in joints]
                self.bank.pressure_drop(p, dur, now, idx)
                detail = f"supply {p:.0f} kPa for {dur:.2f} s"
            elif kind == "disconnect":
                dur = float(body.get("duration_s", 2.0))
                if not (np.isfinite(dur) and dur > 0):
                    raise ValueError(f"duration_s must be > 0, got {dur}")
                out.append(self._status_msg(True, None, f"going silent for {dur:.2f} s", name))
                self._silent_until = now + dur
                if body.get("close"):
                    self._close_after = True
                return out, False
            else:
                raise ValueError("expected {\"truth\": true} or inject in skip, pressureDrop, disconnect")
        except (ValueError, TypeError) as exc:
            out.append(self._status_msg(False, "unknownCommand", f"SIM_: {exc}", name))
            return out, False
        out.append(self._status_msg(True, None, detail, name))
        return out, False


def main(argv: list[str] | None = None) -> int:
    """Serve the simulated controller until interrupted."""
    ap = argparse.ArgumentParser(description="Simulated Sunram7-like robot controller (OpenIGTLink server)")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=DEFAULT_PORT)
    ap.add_argument("--robot-config", type=Path, default=DEFAULT_ROBOT_CONFIG)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    ctl = SimController(SimControllerConfig(host=args.host, port=args.port, robot_config=args.robot_config,
                                            seed=args.seed)).start()
    print(f"simulated robot controller on {args.host}:{ctl.port} ({ctl.model_config.name}, a model)", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        ctl.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
