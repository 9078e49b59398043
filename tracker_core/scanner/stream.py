"""The Access-i image stream: a websocket (``wss://HOST:7788/SRC?sessionId=ID``) read on a background
thread — the one thread that touches that connection (``websocket_client``) — each message decoded into a
``ScannerFrame`` and handed to a thread-safe queue and to listeners.

Frames that cannot be used (malformed JSON, wrong data size, geometry that is not orthonormal or that
disagrees with ``mrSlicePcs``) are rejected with a logged reason and counted in ``stats.rejected``,
never queued. A lost connection is logged, counted and re-opened with exponential back-off; gaps in
the instance numbers (dropped frames) are counted in ``stats.missed``.
"""

from __future__ import annotations

import collections
import datetime as dt
import logging
import queue
import ssl
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from urllib.parse import quote

import numpy as np

from tracker_core.geometry import SlicePose

from .errors import FrameError, ScannerDisconnected, ScannerTimeout
from .frames import ScannerFrame, decode_frame
from .websocket_client import WebSocketClosedError, WebSocketConnection

log = logging.getLogger(__name__)


@dataclass
class StreamStats:
    """Counters of the image stream (a snapshot is returned by ``ImageStream.stats``)."""

    received: int = 0
    accepted: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    """reason → count (reasons as in ``decode_frame``)."""
    ignored: int = 0
    """Messages that are not image frames (e.g. tracking)."""
    missed: int = 0
    """Frames the scanner numbered but this client never received (instance-number gaps)."""
    overflow: int = 0
    """Frames dropped from the queue because nobody read them."""
    disconnects: int = 0
    reconnects: int = 0
    connect_failures: int = 0
    last_error: str = ""

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())


@dataclass(frozen=True)
class StreamEvent:
    """Something the operator should see: ``kind`` in connected / disconnected / rejected / missed."""

    time_s: float
    kind: str
    detail: str


class ImageStream:
    """Receives and decodes image frames in a background thread. ``start()``, then ``get()`` frames."""

    def __init__(self, url: str, session_id: str, ssl_context: ssl.SSLContext | None, *,
                 on_connect: Callable[[bool], None] | None = None, reconnect: bool = True,
                 backoff_initial_s: float = 0.1, backoff_max_s: float = 2.0, open_timeout_s: float = 2.0,
                 queue_size: int = 256, tz: dt.tzinfo = dt.UTC) -> None:
        sep = "&" if "?" in url else "?"
        self.url = f"{url}{sep}sessionId={quote(session_id)}"
        self.ssl_context = ssl_context
        self.on_connect = on_connect
        """Called (in the stream thread) after each successful connection; argument: is a reconnection."""
        self.reconnect = reconnect
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.open_timeout_s = open_timeout_s
        self.tz = tz
        self._queue: queue.Queue[ScannerFrame] = queue.Queue(maxsize=queue_size)
        self._listeners: list[Callable[[ScannerFrame], None]] = []
        self._stats = StreamStats()
        self._events: collections.deque[StreamEvent] = collections.deque(maxlen=200)
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._seq = 0
        self._recent: collections.deque[tuple[int, ScannerFrame]] = collections.deque(maxlen=64)
        self._last_instance: dict[str, int] = {}
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._dead = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------------------ lifecycle
    def start(self, wait_connected_s: float = 3.0) -> ImageStream:
        """Start the thread and wait for the first connection; ``ScannerDisconnected`` if it fails."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="access-i-image-stream", daemon=True)
            self._thread.start()
        if wait_connected_s > 0 and not self._connected.wait(wait_connected_s):
            err = self._stats.last_error
            self.stop()
            raise ScannerDisconnected(f"image websocket {self.url.split('?')[0]} did not connect within "
                                      f"{wait_connected_s:.1f} s ({err or 'no answer'})")
        return self

    def stop(self) -> None:
        """End the stream: the stream thread closes the websocket itself (no other thread touches it, see
        ``websocket_client``) within about ``0.2 s`` + its close handshake."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=3.0)
        self._dead.set()
        with self._cond:
            self._cond.notify_all()

    def __enter__(self) -> ImageStream:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def wait_connected(self, timeout_s: float) -> bool:
        return self._connected.wait(timeout_s)

    @property
    def stats(self) -> StreamStats:
        with self._lock:
            s = self._stats
            return StreamStats(s.received, s.accepted, dict(s.rejected), s.ignored, s.missed, s.overflow,
                               s.disconnects, s.reconnects, s.connect_failures, s.last_error)

    def events(self) -> list[StreamEvent]:
        with self._lock:
            return list(self._events)

    def add_listener(self, callback: Callable[[ScannerFrame], None]) -> None:
        """``callback(frame)`` for every accepted frame, in the stream thread (keep it short)."""
        self._listeners.append(callback)

    # ------------------------------------------------------------------------------ consuming
    def get(self, timeout_s: float = 2.0) -> ScannerFrame:
        """The next accepted frame; ``ScannerTimeout`` if none arrives in time, ``ScannerDisconnected``
        when the stream has ended for good."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return self._queue.get(timeout=min(0.1, max(0.0, deadline - time.monotonic())))
            except queue.Empty:
                if self._dead.is_set():
                    raise ScannerDisconnected(f"image stream closed ({self._stats.last_error or 'stopped'})") from None
                if time.monotonic() >= deadline:
                    raise ScannerTimeout(f"no image frame within {timeout_s:.2f} s (connected: {self.connected}, "
                                         f"rejected so far: {self._stats.rejected_total})") from None

    def drain(self) -> list[ScannerFrame]:
        out = []
        while True:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                return out

    def wait_for_geometry(self, group: int, pose: SlicePose, timeout_s: float = 3.0, *, tol_mm: float = 0.5,
                          tol_deg: float = 0.5, check_inplane: bool = True) -> ScannerFrame:
        """Wait for a frame of slice group ``group``, received after this call, whose geometry matches
        ``pose`` (centre within ``tol_mm``, normal and — if ``check_inplane`` — read direction within
        ``tol_deg``, either sign). This confirms that a geometry change took effect from the frames, not
        from a setter's echo. ``ScannerTimeout`` names the last geometry seen for that group."""
        deadline = time.monotonic() + timeout_s
        cos_tol = float(np.cos(np.deg2rad(tol_deg)))
        last: ScannerFrame | None = None
        with self._cond:
            start_seq = self._seq
            while True:
                for seq, f in self._recent:
                    if seq <= start_seq or f.slice_group_index != group:
                        continue
                    last = f
                    if _matches(f.pose, pose, tol_mm, cos_tol, check_inplane):
                        return f
                start_seq = max(start_seq, self._seq)
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._dead.is_set():
                    seen = repr(last.pose) if last is not None else "no frame of that group"
                    raise ScannerTimeout(f"slice group {group}: geometry {pose!r} not seen in the frames within "
                                         f"{timeout_s:.2f} s (last seen: {seen})")
                self._cond.wait(min(remaining, 0.1))

    # ------------------------------------------------------------------------------ thread
    def _event(self, kind: str, detail: str) -> None:
        self._events.append(StreamEvent(time.time(), kind, detail))

    def _run(self) -> None:
        backoff = self.backoff_initial_s
        ever_connected = False
        while not self._stop.is_set():
            try:
                ws = WebSocketConnection(self.url, self.ssl_context, open_timeout_s=self.open_timeout_s,
                                         max_size=64 * 2**20)
            except Exception as exc:  # any failure to connect is retried with back-off
                with self._lock:
                    self._stats.connect_failures += 1
                    self._stats.last_error = f"connect failed: {exc}"
                log.warning("image websocket: connect to %s failed (%s); retrying in %.2f s",
                            self.url.split("?")[0], exc, backoff)
                if not self.reconnect and ever_connected:
                    break
                if self._stop.wait(backoff):
                    break
                backoff = min(backoff * 2.0, self.backoff_max_s)
                continue
            backoff = self.backoff_initial_s
            with self._lock:
                if ever_connected:
                    self._stats.reconnects += 1
                self._event("connected", "reconnected" if ever_connected else "connected")
            self._connected.set()
            if self.on_connect is not None:
                try:
                    self.on_connect(ever_connected)
                except Exception as exc:  # a failed re-subscription is reported, the stream stays up
                    log.warning("image websocket: on_connect hook failed: %s", exc)
                    with self._lock:
                        self._stats.last_error = f"on_connect failed: {exc}"
            ever_connected = True
            try:
                while not self._stop.is_set():
                    msg = ws.recv(0.2)
                    if msg is not None:
                        self._handle(msg)
            except WebSocketClosedError as exc:
                if not self._stop.is_set():
                    with self._lock:
                        self._stats.disconnects += 1
                        self._stats.last_error = f"connection lost: {exc}"
                        self._event("disconnected", str(exc))
                    log.warning("image websocket: connection lost (%s); reconnecting", exc)
            except Exception as exc:  # never let the thread die on one bad message or socket error
                with self._lock:
                    self._stats.disconnects += 1
                    self._stats.last_error = f"stream error: {exc}"
                    self._event("disconnected", str(exc))
                log.warning("image websocket: stream error (%s); reconnecting", exc)
            finally:
                self._connected.clear()
                ws.close()
            if not self.reconnect:
                break
        self._dead.set()
        with self._cond:
            self._cond.notify_all()

    def _handle(self, msg: str | bytes) -> None:
        with self._lock:
            self._stats.received += 1
        try:
            frame = decode_frame(msg, tz=self.tz)
        except FrameError as exc:
            with self._lock:
                if exc.reason == "notImage":
                    self._stats.ignored += 1
                    return
                self._stats.rejected[exc.reason] = self._stats.rejected.get(exc.reason, 0) + 1
                self._event("rejected", str(exc))
            log.warning("image websocket: %s", exc)
            return
        with self._cond:
            self._stats.accepted += 1
            key = frame.series_uuid
            prev = self._last_instance.get(key)
            if prev is not None and frame.instance_number > prev + 1:
                gap = frame.instance_number - prev - 1
                self._stats.missed += gap
                self._event("missed", f"{gap} frame(s) missing before instance {frame.instance_number}")
                log.warning("image stream: %d frame(s) missing before instance %d", gap, frame.instance_number)
            self._last_instance[key] = max(frame.instance_number, prev or 0)
            self._seq += 1
            self._recent.append((self._seq, frame))
            if self._queue.full():
                try:
                    self._queue.get_nowait()
                    self._stats.overflow += 1
                except queue.Empty:
                    pass
            self._queue.put_nowait(frame)
            self._cond.notify_all()
        for cb in list(self._listeners):
            try:
                cb(frame)
            except Exception:
                log.exception("image stream listener failed")


def _matches(got: SlicePose, want: SlicePose, tol_mm: float, cos_tol: float, check_inplane: bool) -> bool:
    if float(np.linalg.norm(got.position - want.position)) > tol_mm:
        return False
    if abs(float(got.normal @ want.normal)) < cos_tol:
        return False
    return not (check_inplane and abs(float(got.read @ want.read)) < cos_tol)
