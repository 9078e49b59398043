"""An operator request is handled while the tracking loop waits for the scanner, not after the next frame
(the console's buttons must react at once), and such interruptions do not hide a silent scanner."""

from __future__ import annotations

import threading
import time

import pytest

from console.headless import guided_requests
from console.scenario import FaultSpec, Scenario
from console.sim_faults import FaultInjector
from console.sim_suite import suite_for_scenario
from console.worker import ProcedureWorker, State
from console.worker import events as ev
from console.worker import requests as rq
from console.worker.procedure import BiopsyProcedure, ProcedureConfig
from tracker_core.scanner import simulator_licence_path

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]


def _threaded_worker(sc: Scenario, suite, segmenter, **overrides) -> ProcedureWorker:
    kw: dict = {"max_consecutive_misses": 10_000, "act_on_estimates": False, **overrides}
    cfg = ProcedureConfig(scanner_url=suite.scanner_url, scanner_ws_url=suite.scanner_ws_url,
                          scanner_ca_pem=suite.scanner_cert_pem, licence_file=simulator_licence_path(),
                          robot_port=suite.robot.port, **kw)
    return ProcedureWorker(BiopsyProcedure(cfg, segmenter=segmenter)).start()


def _to_tracking(w: ProcedureWorker, sc: Scenario) -> None:
    for r in guided_requests(sc):
        w.submit(r)
        assert w.wait_until_idle(120), r.kind
        assert w.state not in (State.ABORTED, State.EMERGENCY), (r.kind, w.state)
    assert w.state is State.TRACKING


def test_pause_is_handled_while_waiting_for_the_next_frame(classical_segmenter):
    # A slow scanner (2 s per slice): after a frame the loop waits ~2 s for the next one. A pause submitted in
    # that wait must take effect before the next frame is received, not after it has been processed.
    sc = Scenario(seed=5, step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, slice_period_s=2.0,
                  volume_duration_s=1.0)
    suite = suite_for_scenario(sc).start()
    w = _threaded_worker(sc, suite, classical_segmenter, frame_timeout_s=6.0)
    order: list[str] = []
    first_frame = threading.Event()

    def record(e: ev.Event) -> None:
        if isinstance(e, ev.FrameReceived):
            order.append("frame")
            first_frame.set()
        elif isinstance(e, ev.StateChanged) and e.new == State.PAUSED.value:
            order.append("paused")

    w.subscribe(record)
    try:
        _to_tracking(w, sc)
        assert first_frame.wait(30), "no frame while tracking"
        time.sleep(0.3)  # the frame has been processed; the loop now waits for the next one
        n_before = order.count("frame")
        w.submit(rq.PauseTracking())
        assert w.wait_until_idle(30)
        assert w.state is State.PAUSED
        assert order[n_before:][:1] == ["paused"], order  # no frame received between the request and the pause
        # and tracking goes on after a resume
        w.submit(rq.StartTracking())
        assert w.wait_until_idle(30) and w.state is State.TRACKING
    finally:
        w.stop()
        suite.stop()


def test_requests_do_not_hide_a_silent_scanner(classical_segmenter):
    # The scanner stops delivering frames while tracking; the operator keeps pressing buttons (refused ones
    # here), each of which interrupts the wait for a frame. The frame timeout still ends the procedure safely.
    sc = Scenario(seed=5, step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, slice_period_s=0.15,
                  volume_duration_s=1.0,
                  faults=(FaultSpec("drop_frames", after_state="tracking", params={"count": 100_000}),))
    suite = suite_for_scenario(sc).start()
    w = _threaded_worker(sc, suite, classical_segmenter, frame_timeout_s=2.0)
    w.subscribe(FaultInjector(suite, sc.faults))
    ended: list[ev.ProcedureEnded] = []
    refused: list[str] = []
    w.subscribe(lambda e: ended.append(e) if isinstance(e, ev.ProcedureEnded) else None)
    w.subscribe(lambda e: refused.append(e.request) if isinstance(e, ev.RequestRefused) else None)
    try:
        _to_tracking(w, sc)
        deadline = time.monotonic() + 60
        while not w.state.is_terminal and time.monotonic() < deadline:
            w.submit(rq.Connect())  # refused while tracking, but it is a request the loop must look at
            time.sleep(0.03)
        assert w.state is State.ABORTED, w.state
        assert refused.count("Connect") > 10  # the loop was interrupted many times
        assert ended and "no image frame within 2.00 s" in ended[-1].outcome, ended
        assert suite.robot.state in ("STOP", "EMERGENCY")
    finally:
        w.stop()
        suite.stop()


def test_no_motion_starts_once_a_pause_is_waiting(classical_segmenter):
    # The pause arrives just as the correction loop has decided to insert the next step (submitted from the
    # worker's own CorrectionApplied event, before the motion is commanded): the needle must not start moving.
    sc = Scenario(seed=5, step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, slice_period_s=0.15,
                  volume_duration_s=1.0)
    suite = suite_for_scenario(sc).start()
    w = _threaded_worker(sc, suite, classical_segmenter, act_on_estimates=True)
    order: list[str] = []
    tracking = threading.Event()

    def record(e: ev.Event) -> None:
        if isinstance(e, ev.StateChanged) and e.new == State.TRACKING.value:
            tracking.set()
        elif (isinstance(e, ev.CorrectionApplied) and e.action in ("continue", "reref") and tracking.is_set()
              and "pause requested" not in order):
            order.append("pause requested")
            w.submit(rq.PauseTracking())
        elif isinstance(e, ev.JointState) and e.moving and order:
            order.append("motion started")
        elif isinstance(e, ev.StateChanged) and e.new == State.PAUSED.value:
            order.append("paused")

    w.subscribe(record)
    try:
        _to_tracking(w, sc)
        deadline = time.monotonic() + 60
        while "paused" not in order and time.monotonic() < deadline:
            time.sleep(0.05)
        assert order[:2] == ["pause requested", "paused"], order
        assert w.state is State.PAUSED
    finally:
        w.stop()
        suite.stop()


def test_a_long_motion_requested_while_waiting_is_not_a_silent_scanner(classical_segmenter):
    # A retraction requested while the loop waits for a frame takes longer (10 mm = 40 steps of the insertion
    # stepper at 10 Hz: 4 s) than the frame timeout (2 s). The scanner went on delivering during the motion
    # (those frames are discarded), so the wait that resumes afterwards must not count it as scanner silence.
    sc = Scenario(seed=5, step_rate_loaded_hz=10.0, step_rate_unloaded_hz=200.0, slice_period_s=1.0,
                  volume_duration_s=1.0)
    suite = suite_for_scenario(sc).start()
    w = _threaded_worker(sc, suite, classical_segmenter, frame_timeout_s=2.0)
    frames_after: list[float] = []
    inserted = threading.Event()

    def record(e: ev.Event) -> None:
        if isinstance(e, ev.JointState) and not e.moving and inserted.is_set():
            frames_after.clear()
        elif isinstance(e, ev.FrameReceived) and inserted.is_set():
            frames_after.append(e.received_at_s)

    w.subscribe(record)
    try:
        _to_tracking(w, sc)
        time.sleep(1.3)  # mostly waiting for the next 1 s slice
        inserted.set()
        w.submit(rq.Retract(depth_mm=10.0))
        assert w.wait_until_idle(60)
        deadline = time.monotonic() + 30
        while len(frames_after) < 2 and w.state is State.TRACKING and time.monotonic() < deadline:
            time.sleep(0.1)
        assert w.state is State.TRACKING, (w.state, w.procedure.outcome)
        assert len(frames_after) >= 2  # tracking goes on with frames after the motion
    finally:
        w.stop()
        suite.stop()
