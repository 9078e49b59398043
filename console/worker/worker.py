"""The procedure worker: one background thread that owns the procedure; everything else sends requests.

* Requests are immutable (:mod:`console.worker.requests`) and go through one queue, so the browser's many
  callback threads and the headless CLI share one code path and never race.
* Events (:mod:`console.worker.events`) go to subscribers; the worker never touches widgets.
* EMERGENCY does not wait in the queue: :meth:`ProcedureWorker.emergency` acts on the robot at once from the
  calling thread (the robot link's emergency is thread-safe) and the worker then settles into EMERGENCY.
* ``synchronous=True`` runs requests in the caller's thread (tests): ``submit`` returns after handling and
  :meth:`step` runs one loop iteration.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import traceback
from collections.abc import Callable
from typing import Protocol

from .events import Event, Fault, RequestRefused, StateChanged
from .requests import Emergency, Request, Shutdown
from .states import State, refusal_reason

log = logging.getLogger(__name__)

Subscriber = Callable[[Event], None]


class WorkerContext(Protocol):
    """What a procedure may do to the worker."""

    @property
    def state(self) -> State: ...

    def set_state(self, new: State, reason: str = "") -> None: ...

    def publish(self, event: Event) -> None: ...

    def requests_pending(self) -> bool:
        """True while an operator request (or an EMERGENCY already sent to the robot) waits to be handled: a
        background step that is only waiting (for a frame) returns early, and starts no motion, so that the
        request — a pause, a stop — is handled at once."""
        ...


class Procedure(Protocol):
    """The behaviour behind the requests (``console.worker.procedure.BiopsyProcedure``)."""

    def handle(self, request: Request, ctx: WorkerContext) -> None:
        """Carry out an admitted request; raise to refuse or fault (the worker reports it)."""

    def step(self, ctx: WorkerContext) -> bool:
        """One bounded piece of background work (a tracking update); True if it did something."""

    def emergency(self, reason: str) -> None:
        """Stop all motion now; called from any thread, must be thread-safe and never block long."""

    def close(self) -> None:
        """Release links (robot made safe first)."""


class RequestError(Exception):
    """A request that was admitted by state but could not be carried out; becomes ``RequestRefused``."""


class ProcedureWorker:
    def __init__(self, procedure: Procedure, *, synchronous: bool = False, idle_wait_s: float = 0.05) -> None:
        self.procedure = procedure
        self.synchronous = synchronous
        self._idle_wait_s = idle_wait_s
        self._queue: queue.Queue[Request] = queue.Queue()
        self._subscribers: list[Subscriber] = []
        self._sub_lock = threading.Lock()
        self._state = State.IDLE
        self._state_lock = threading.RLock()
        self._seq = 0
        self._seq_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._emergency_pending: str | None = None
        self._idle = threading.Event()
        self._idle.set()

    # ------------------------------------------------------------------ context
    @property
    def state(self) -> State:
        with self._state_lock:
            return self._state

    def set_state(self, new: State, reason: str = "") -> None:
        with self._state_lock:
            old = self._state
            if old is State.EMERGENCY and new is not State.EMERGENCY and new is not State.IDLE:
                raise RequestError("EMERGENCY is active; only a restart leaves it")
            if old is new:
                return
            self._state = new
        self.publish(StateChanged(old=old.value, new=new.value, reason=reason))

    def publish(self, event: Event) -> None:
        with self._seq_lock:
            self._seq += 1
            seq = self._seq
        ev = _with_seq(event, seq)
        with self._sub_lock:
            subs = list(self._subscribers)
        for s in subs:
            try:
                s(ev)
            except Exception:  # a broken subscriber must not stop the procedure
                log.exception("subscriber %r failed on %s", s, ev.kind)

    def subscribe(self, fn: Subscriber) -> Callable[[], None]:
        with self._sub_lock:
            self._subscribers.append(fn)

        def unsubscribe() -> None:
            with self._sub_lock:
                if fn in self._subscribers:
                    self._subscribers.remove(fn)

        return unsubscribe

    def requests_pending(self) -> bool:
        with self._state_lock:
            emergency = self._emergency_pending is not None
        return emergency or not self._queue.empty()

    # ------------------------------------------------------------------ requests
    def submit(self, request: Request) -> None:
        """Queue a request (or, synchronous, handle it now). Emergency is never queued."""
        if isinstance(request, Emergency):
            self.emergency(request.reason)
            return
        if self.synchronous:
            self._handle(request)
        else:
            self._idle.clear()
            self._queue.put(request)

    def emergency(self, reason: str = "operator EMERGENCY") -> None:
        """Stop the robot now, from any thread; the worker moves to EMERGENCY."""
        try:
            self.procedure.emergency(reason)
        except Exception as exc:  # still enter EMERGENCY: the operator must see it
            log.exception("emergency stop raised")
            self.publish(Fault(source="robot", reason=f"EMERGENCY command failed: {exc}", fatal=True))
        with self._state_lock:
            self._emergency_pending = reason
        if self.synchronous or self._thread is None:
            self._settle_emergency()

    def _settle_emergency(self) -> None:
        with self._state_lock:
            reason = self._emergency_pending
            self._emergency_pending = None
        if reason is not None:
            self.set_state(State.EMERGENCY, reason)

    def _handle(self, request: Request) -> None:
        if isinstance(request, Shutdown):
            self._stop.set()
            return
        why = refusal_reason(request.kind, self.state)
        if why is not None:
            self.publish(RequestRefused(request=request.kind, reason=why))
            return
        try:
            self.procedure.handle(request, self)
        except RequestError as exc:
            self.publish(RequestRefused(request=request.kind, reason=str(exc)))
        except Exception as exc:
            log.error("request %s failed: %s\n%s", request.kind, exc, traceback.format_exc())
            self.publish(Fault(source="worker", reason=f"{request.kind} failed: {exc}", fatal=False))
            self.publish(RequestRefused(request=request.kind, reason=f"failed: {exc}"))

    # ------------------------------------------------------------------ loop
    def step(self) -> bool:
        """One iteration: pending emergency, then one request, then one piece of background work."""
        self._settle_emergency()
        did = False
        try:
            req = self._queue.get_nowait()
        except queue.Empty:
            req = None
        if req is not None:
            self._handle(req)
            did = True
            if self._queue.empty():
                self._idle.set()  # every queued request handled (background tracking may go on)
        self._settle_emergency()
        if self.state in (State.TRACKING,):
            try:
                did = self.procedure.step(self) or did
            except Exception as exc:
                log.error("background step failed: %s\n%s", exc, traceback.format_exc())
                self.publish(Fault(source="tracker", reason=f"tracking step failed: {exc}", fatal=True))
                try:
                    self.procedure.emergency(f"tracking step failed: {exc}")
                finally:
                    if self.state is not State.EMERGENCY:
                        self.set_state(State.ABORTED, f"tracking step failed: {exc}")
            self._settle_emergency()
        return did

    def start(self) -> ProcedureWorker:
        if self.synchronous:
            raise RuntimeError("a synchronous worker has no thread; call step()")
        if self._thread is not None:
            return self
        self._thread = threading.Thread(target=self._run, name="procedure-worker", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            did = self.step()
            if not did:
                if self._queue.empty():
                    self._idle.set()
                time.sleep(self._idle_wait_s if self.state is not State.TRACKING else 0.0)

    def wait_until_idle(self, timeout: float = 30.0) -> bool:
        """Block until every submitted request has been handled (tracking may still be running);
        True if so within ``timeout``."""
        if self.synchronous:
            return True
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self._queue.empty() and self._idle.wait(0.05):
                return True
        return False

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the thread and close the procedure (which makes the robot safe)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        self.procedure.close()


def _with_seq(event: Event, seq: int) -> Event:
    object.__setattr__(event, "seq", seq)
    return event
