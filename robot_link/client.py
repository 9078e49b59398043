"""OpenIGTLink client of a robot controller that speaks /work/shared/robot-igtl.md (real or simulated).

Every command is sent as ``<PREFIX>_<id>`` and waits for its ``ACK_<id>`` echo and then its ``STATUS``
(with ``REACHABLE_TARGET`` / ``TRUTH`` between them where the contract has one); a ``STATUS`` with
``ok: false`` raises :class:`RobotRefused` with the contract's reason. ``JOINT_STATE`` and
``CURRENT_POSITION`` are kept as the latest values and pushed to subscribers. A watchdog marks the link
down after ``watchdog_s`` (0.5 s) without any message and emits a :class:`LinkEvent`; :meth:`emergency`
never waits behind another command. All public methods are thread-safe.

Callbacks run on the client's reader thread: keep them short and never call a blocking command from one.
"""

from __future__ import annotations

import itertools
import json
import logging
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import pyigtl
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray, check_transform

from .errors import RobotDisconnected, RobotError, RobotProtocolError, RobotRefused, RobotTimeout
from .igtl_wire import (
    DEFAULT_PORT,
    REASONS,
    STATES,
    ConnectionClosed,
    WireError,
    json_message,
    message_text,
    orthonormalize,
    read_message,
    split_device_name,
    string_message,
    transform_message,
)
from .sim_world import Truth

log = logging.getLogger(__name__)

LinkEventKind = Literal["connected", "silent", "restored", "closed"]


@dataclass(frozen=True)
class LinkEvent:
    """A change of the link: ``silent`` when the watchdog fires, ``restored`` when messages resume."""

    kind: LinkEventKind
    t: float
    detail: str = ""


@dataclass(frozen=True)
class Status:
    """One ``STATUS`` from the controller."""

    state: str
    ok: bool
    reason: str | None
    frame: str
    moving: bool
    detail: str = ""
    device: str | None = None
    received_at: float = 0.0

    @classmethod
    def parse(cls, text: str) -> Status:
        try:
            b = json.loads(text)
            st = cls(
                state=str(b["state"]), ok=bool(b["ok"]), reason=b.get("reason") or None, frame=str(b["frame"]),
                moving=bool(b["moving"]), detail=str(b.get("detail") or ""), device=b.get("device"),
                received_at=time.time(),
            )
        except (ValueError, KeyError, TypeError) as exc:
            raise RobotProtocolError(f"STATUS is not the contract's JSON ({exc}): {text[:200]!r}") from exc
        if st.state not in STATES:
            raise RobotProtocolError(f"STATUS names an unknown state {st.state!r}")
        if not st.ok and st.reason not in REASONS:
            raise RobotProtocolError(f"STATUS refusal with an unknown reason {st.reason!r}")
        return st

    def as_dict(self) -> dict[str, Any]:
        return {"state": self.state, "ok": self.ok, "reason": self.reason, "frame": self.frame,
                "moving": self.moving, "detail": self.detail, "device": self.device}


@dataclass(frozen=True)
class JointState:
    """One ``JOINT_STATE``: the step counts the controller BELIEVES (no encoders)."""

    q: tuple[int, ...]
    moving: bool
    supply_kPa: float
    t: float
    received_at: float

    @classmethod
    def parse(cls, text: str) -> JointState:
        try:
            b = json.loads(text)
            if b.get("unit") != "steps":
                raise ValueError(f"unit must be 'steps', got {b.get('unit')!r}")
            return cls(tuple(int(v) for v in b["q"]), bool(b["moving"]), float(b["supply_kPa"]), float(b["t"]),
                       time.time())
        except (ValueError, KeyError, TypeError) as exc:
            raise RobotProtocolError(f"JOINT_STATE is not the contract's JSON ({exc}): {text[:200]!r}") from exc


@dataclass
class _Pending:
    device: str
    text: str
    acked: bool = False
    ack_text: str | None = None
    extras: dict[str, Any] = field(default_factory=dict)
    status: Status | None = None
    error: RobotError | None = None
    done: threading.Event = field(default_factory=threading.Event)


class RobotClient:
    """Client of one robot controller. ``with RobotClient(port=p) as robot: robot.set_state("CALIBRATION")``."""

    def __init__(
        self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *, timeout_s: float = 2.0,
        watchdog_s: float = 0.5, connect_timeout_s: float = 3.0,
    ) -> None:
        if timeout_s <= 0 or watchdog_s <= 0:
            raise ValueError(f"timeout_s and watchdog_s must be > 0, got {timeout_s}, {watchdog_s}")
        self.host, self.port = host, port
        self.timeout_s, self.watchdog_s, self.connect_timeout_s = timeout_s, watchdog_s, connect_timeout_s
        self._sock: socket.socket | None = None
        self._send_lock = threading.Lock()
        self._lock = threading.RLock()
        self._ids = itertools.count(1)
        self._pending: dict[str, _Pending] = {}
        self._awaiting_status: deque[str] = deque()  # ids ACKed whose STATUS is next in the stream
        self._subs: dict[str, list[Callable[[Any], None]]] = {
            "JOINT_STATE": [], "CURRENT_POSITION": [], "STATUS": [], "event": []}
        self._joint_state: JointState | None = None
        self._current_position: FloatArray | None = None
        self._status: Status | None = None
        self._last_rx = 0.0
        self._link_ok = False
        self._closing = threading.Event()
        self._threads: list[threading.Thread] = []
        self._js_cond = threading.Condition(self._lock)

    # ----- lifecycle ------------------------------------------------------------------------------
    def connect(self) -> RobotClient:
        """Open the TCP link and start the reader and watchdog threads."""
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
        except OSError as exc:
            raise RobotDisconnected(f"cannot connect to robot controller at {self.host}:{self.port}: {exc}") from exc
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(None)
        self._closing.clear()
        with self._lock:
            self._sock = sock
            self._last_rx = time.monotonic()
            self._link_ok = True
        for target, name in ((self._reader, "reader"), (self._watchdog, "watchdog")):
            t = threading.Thread(target=target, args=(sock,), name=f"robot-client-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        self._emit(LinkEvent("connected", time.time(), f"{self.host}:{self.port}"))
        return self

    def close(self) -> None:
        self._closing.set()
        with self._lock:
            sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        self._threads.clear()

    def __enter__(self) -> RobotClient:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----- state ----------------------------------------------------------------------------------
    @property
    def link_ok(self) -> bool:
        """True while messages keep arriving (within the watchdog interval)."""
        with self._lock:
            return self._link_ok

    @property
    def status(self) -> Status | None:
        """The latest ``STATUS`` (answer or spontaneous)."""
        with self._lock:
            return self._status

    @property
    def state(self) -> str | None:
        with self._lock:
            return self._status.state if self._status else None

    @property
    def joint_state(self) -> JointState | None:
        with self._lock:
            return self._joint_state

    @property
    def current_position(self) -> FloatArray | None:
        """Latest ``CURRENT_POSITION`` (needle-guide pose from FK of the believed ``q``)."""
        with self._lock:
            return None if self._current_position is None else self._current_position.copy()

    def subscribe(self, kind: Literal["JOINT_STATE", "CURRENT_POSITION", "STATUS", "event"],
                  callback: Callable[[Any], None]) -> Callable[[], None]:
        """Call ``callback`` with each new value; returns a function that unsubscribes."""
        if kind not in self._subs:
            raise ValueError(f"unknown subscription {kind!r}; choose from {list(self._subs)}")
        with self._lock:
            self._subs[kind].append(callback)

        def unsubscribe() -> None:
            with self._lock:
                if callback in self._subs[kind]:
                    self._subs[kind].remove(callback)

        return unsubscribe

    def wait_for_joint_state(
        self, predicate: Callable[[JointState], bool], timeout_s: float | None = None
    ) -> JointState:
        """Block until a ``JOINT_STATE`` satisfies ``predicate``; raises RobotTimeout."""
        deadline = time.monotonic() + (timeout_s if timeout_s is not None else self.timeout_s)
        with self._js_cond:
            while True:
                js = self._joint_state
                if js is not None and predicate(js):
                    return js
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RobotTimeout(f"no JOINT_STATE satisfied the condition in time (last: {js})")
                if not self._link_ok:
                    raise RobotDisconnected("link down while waiting for JOINT_STATE")
                self._js_cond.wait(min(left, 0.05))

    def wait_until_idle(self, timeout_s: float = 30.0) -> JointState:
        """Block until a ``JOINT_STATE`` received after this call says the robot is not moving."""
        t0 = time.time()
        return self.wait_for_joint_state(lambda js: js.received_at > t0 and not js.moving, timeout_s)

    # ----- commands -------------------------------------------------------------------------------
    def set_state(self, state: str) -> Status:
        """``CMD_<id>``: go to a workflow state."""
        if state not in STATES:
            raise ValueError(f"unknown workflow state {state!r}; choose from {STATES}")
        if state == "EMERGENCY":
            return self.emergency()
        return self._command("CMD", string_message, state)[0]

    def emergency(self) -> Status:
        """``CMD_<id> EMERGENCY``: always sendable, never queued behind another command.

        Sent even while the watchdog says the link is silent; if the connection is closed, one
        reconnection is tried first.
        """
        with self._lock:
            closed = self._sock is None
        if closed:
            self.close()
            self.connect()
        return self._command("CMD", string_message, "EMERGENCY", emergency=True)[0]

    def send_registration(self, T_robot_patient: ArrayLike) -> Status:
        """``CLB_<id>``: the registration result ``T_robot_patient`` (only in CALIBRATION)."""
        T = check_transform(T_robot_patient, "T_robot_patient")
        return self._command("CLB", transform_message, T)[0]

    def send_target(self, T_target: ArrayLike) -> tuple[Status, FloatArray]:
        """``TGT_<id>``: target pose (origin = target, +z = needle direction) → (STATUS, REACHABLE_TARGET).

        When unreachable, raises :class:`RobotRefused` (reason ``unreachable``) whose ``.status`` has
        ``"reachable_target"``: the nearest reachable pose the controller proposed.
        """
        T = check_transform(T_target, "T_target")
        st, extras = self._command("TGT", transform_message, T, expect="REACHABLE_TARGET", raise_refused=False)
        if not st.ok:
            d = st.as_dict()
            if "REACHABLE_TARGET" in extras:
                d["reachable_target"] = orthonormalize(extras["REACHABLE_TARGET"]).tolist()
            raise RobotRefused(str(st.reason), d, "TGT")
        if "REACHABLE_TARGET" not in extras:
            raise RobotProtocolError("TGT_ accepted without REACHABLE_TARGET")
        return st, orthonormalize(extras["REACHABLE_TARGET"])

    def move_joints(self, steps: ArrayLike) -> Status:
        """``JOINTS_<id>``: absolute set-points in whole steps (MOVE_TO_TARGET or MANUAL)."""
        return self._command("JOINTS", json_message, {"q": _whole_steps(steps, "steps"), "unit": "steps"})[0]

    def insert(self, depth_mm: float) -> Status:
        """``INSERT_<id>``: advance the needle by ``depth_mm`` (negative retracts)."""
        d = float(depth_mm)
        if not np.isfinite(d):
            raise ValueError(f"depth_mm must be finite, got {depth_mm}")
        return self._command("INSERT", json_message, {"depth_mm": d})[0]

    def rereference(self, steps: ArrayLike) -> Status:
        """``REREF_<id>``: tell the controller its counts are wrong; these are the true positions (no motion)."""
        return self._command("REREF", json_message, {"q": _whole_steps(steps, "steps"), "unit": "steps"})[0]

    def send_needle_pose(self, T_needle: ArrayLike) -> Status:
        """``NPOS_<id>``: needle pose seen in MRI, for the controller's log."""
        return self._command("NPOS", transform_message, check_transform(T_needle, "T_needle"))[0]

    def sim_inject(self, kind: Literal["skip", "pressureDrop", "disconnect"], **params: Any) -> Status:
        """Simulator only: ``SIM_<id> {"inject": kind, ...}``."""
        return self._command("SIM", json_message, {"inject": kind, **params})[0]

    def sim_truth(self) -> Truth:
        """Simulator only: ``SIM_<id> {"truth": true}`` → the ``TRUTH`` body."""
        _, extras = self._command("SIM", json_message, {"truth": True}, expect="TRUTH")
        if "TRUTH" not in extras:
            raise RobotProtocolError("SIM_ truth answered without TRUTH")
        try:
            return Truth.from_json(json.loads(extras["TRUTH"]))
        except ValueError as exc:
            raise RobotProtocolError(str(exc)) from exc

    def send_raw(self, prefix: str, message: pyigtl.MessageBase) -> Status:
        """Send ``message`` as ``<prefix>_<id>`` (any prefix, e.g. to see an unknown one refused)."""

        def build(name: str, _: Any) -> pyigtl.MessageBase:
            message.device_name = name
            return message

        return self._command(prefix, build, None)[0]

    # ----- internals ------------------------------------------------------------------------------
    def _command(
        self, prefix: str, build: Callable[[str, Any], pyigtl.MessageBase], body: Any, *, expect: str | None = None,
        emergency: bool = False, raise_refused: bool = True,
    ) -> tuple[Status, dict[str, Any]]:
        ident = str(next(self._ids))
        name = f"{prefix}_{ident}"
        msg = build(name, body)
        pend = _Pending(name, message_text(msg))
        with self._lock:
            sock = self._sock
            if sock is None:
                raise RobotDisconnected(f"{name}: not connected")
            if not self._link_ok and not emergency:
                raise RobotDisconnected(f"{name}: link is silent (watchdog); not sending")
            self._pending[ident] = pend
        try:
            data = msg.pack()
            with self._send_lock:
                sock.sendall(data)
        except OSError as exc:
            with self._lock:
                self._pending.pop(ident, None)
            raise RobotDisconnected(f"{name}: send failed: {exc}") from exc
        if not pend.done.wait(self.timeout_s):
            with self._lock:
                self._pending.pop(ident, None)
            what = "STATUS" if pend.acked else f"ACK_{ident}"
            raise RobotTimeout(f"{name}: no {what} within {self.timeout_s:.2f} s")
        if pend.error is not None:
            raise pend.error
        st = pend.status
        assert st is not None
        if pend.ack_text is not None and pend.ack_text != pend.text:
            raise RobotProtocolError(f"{name}: ACK echoed {pend.ack_text[:80]!r}, sent {pend.text[:80]!r}")
        if expect is not None and expect not in pend.extras and st.ok:
            raise RobotProtocolError(f"{name}: STATUS ok but no {expect}")
        if not st.ok and raise_refused:
            raise RobotRefused(str(st.reason), st.as_dict(), name)
        return st, pend.extras

    def _emit(self, ev: LinkEvent) -> None:
        self._notify("event", ev)

    def _notify(self, kind: str, value: Any) -> None:
        with self._lock:
            subs = list(self._subs[kind])
        for cb in subs:
            try:
                cb(value)
            except Exception:
                log.exception("robot client: %s subscriber failed", kind)

    def _fail_pending(self, err: RobotError) -> None:
        with self._lock:
            pend = list(self._pending.values())
            self._pending.clear()
            self._awaiting_status.clear()
        for p in pend:
            p.error = err
            p.done.set()

    def _reader(self, sock: socket.socket) -> None:
        while not self._closing.is_set():
            try:
                msg = read_message(sock)
            except (ConnectionClosed, OSError, WireError) as exc:
                if not self._closing.is_set():
                    with self._lock:
                        self._link_ok = False
                        if self._sock is sock:
                            self._sock = None
                    self._fail_pending(RobotDisconnected(f"link closed: {exc}"))
                    self._emit(LinkEvent("closed", time.time(), str(exc)))
                return
            restored = False
            with self._lock:
                self._last_rx = time.monotonic()
                if not self._link_ok:
                    self._link_ok = True
                    restored = True
            if restored:
                self._emit(LinkEvent("restored", time.time(), "messages arrive again"))
            try:
                self._dispatch(msg)
            except RobotProtocolError as exc:
                log.warning("robot client: %s", exc)

    def _dispatch(self, msg: Any) -> None:
        name = msg.device_name
        prefix, ident = split_device_name(name)
        if prefix == "ACK" and ident is not None:
            with self._lock:
                p = self._pending.get(ident)
                if p is not None:
                    p.acked = True
                    p.ack_text = message_text(msg)
                self._awaiting_status.append(ident)
            return
        if name == "STATUS":
            if not isinstance(msg, pyigtl.StringMessage):
                raise RobotProtocolError("STATUS must be a STRING message")
            try:
                st = Status.parse(msg.string)
            except RobotProtocolError as exc:
                with self._lock:
                    ident2 = self._awaiting_status.popleft() if self._awaiting_status else None
                    p = self._pending.pop(ident2, None) if ident2 else None
                if p is not None:
                    p.error = exc
                    p.done.set()
                raise
            with self._lock:
                self._status = st
                p = None
                head = self._awaiting_status[0] if self._awaiting_status else None
                # The STATUS right after ACK_<id> answers <id>; a controller that names the command it
                # answers ("device", our extension) is trusted over stream order.
                if head is not None and (st.device is None or st.device.endswith(f"_{head}")):
                    self._awaiting_status.popleft()
                    p = self._pending.pop(head, None)
            if p is not None:
                p.status = st
                p.done.set()
            self._notify("STATUS", st)
            return
        if name in ("REACHABLE_TARGET", "TRUTH"):
            with self._lock:
                head = self._awaiting_status[0] if self._awaiting_status else None
                p = self._pending.get(head) if head else None
                if p is not None:
                    p.extras[name] = msg.matrix if name == "REACHABLE_TARGET" else msg.string
            return
        if name == "JOINT_STATE":
            js = JointState.parse(msg.string)
            with self._js_cond:
                self._joint_state = js
                self._js_cond.notify_all()
            self._notify("JOINT_STATE", js)
            return
        if name == "CURRENT_POSITION":
            T = orthonormalize(msg.matrix)
            with self._lock:
                self._current_position = T
            self._notify("CURRENT_POSITION", T)
            return
        log.info("robot client: ignoring unexpected message %s (%s)", name, getattr(msg, "message_type", "?"))

    def _watchdog(self, sock: socket.socket) -> None:
        period = min(0.05, self.watchdog_s / 5.0)
        while not self._closing.wait(period):
            fired = False
            with self._lock:
                if self._sock is not sock:
                    return
                silent_for = time.monotonic() - self._last_rx
                if self._link_ok and silent_for > self.watchdog_s:
                    self._link_ok = False
                    fired = True
            if fired:
                with self._js_cond:
                    self._js_cond.notify_all()
                self._fail_pending(RobotDisconnected(f"controller silent for {silent_for:.2f} s (watchdog)"))
                self._emit(LinkEvent("silent", time.time(), f"no message for {silent_for:.2f} s"))


def _whole_steps(steps: ArrayLike, name: str) -> list[int]:
    a = np.asarray(steps, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(a)) or not np.all(a == np.round(a)):
        raise ValueError(f"{name}: set-points must be whole steps, got {a.tolist()}")
    return [int(v) for v in a]
