"""EMERGENCY reaches the robot at once from any thread and in every state of the procedure."""

from __future__ import annotations

import threading
import time

import pytest

from console.headless import guided_requests
from console.scenario import Scenario
from console.sim_suite import suite_for_scenario
from console.worker import ProcedureWorker, State
from console.worker import events as ev
from console.worker import requests as rq
from console.worker.procedure import BiopsyProcedure, ProcedureConfig
from tracker_core.scanner import simulator_licence_path

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]

SC = Scenario(seed=5, step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, slice_period_s=0.15,
              volume_duration_s=1.0)


@pytest.fixture()
def suite():
    s = suite_for_scenario(SC).start()
    yield s
    s.stop()


def _worker(suite, segmenter, synchronous=True):
    # Tracking must keep running whatever the segmenter sees, so the EMERGENCY hits a live loop.
    cfg = ProcedureConfig(scanner_url=suite.scanner_url, scanner_ws_url=suite.scanner_ws_url,
                          scanner_ca_pem=suite.scanner_cert_pem, licence_file=simulator_licence_path(),
                          robot_port=suite.robot.port, max_consecutive_misses=10_000, act_on_estimates=False)
    return ProcedureWorker(BiopsyProcedure(cfg, segmenter=segmenter), synchronous=synchronous)


def test_emergency_at_every_step_of_the_guided_flow(suite, classical_segmenter):
    """After each request the robot is sent EMERGENCY; the worker refuses everything after it."""
    reqs = guided_requests(SC)
    for n in range(1, len(reqs) + 1):
        w = _worker(suite, classical_segmenter)
        seen: list[ev.Event] = []
        w.subscribe(seen.append)
        for r in reqs[:n]:
            w.submit(r)
        before = w.state
        w.submit(rq.Emergency(reason=f"test after {reqs[n - 1].kind}"))
        assert w.state is State.EMERGENCY, before
        assert suite.robot.state == "EMERGENCY"
        w.submit(rq.InsertStep(depth_mm=5.0))
        refused = [e for e in seen if isinstance(e, ev.RequestRefused) and e.request == "InsertStep"]
        assert refused and "EMERGENCY" in refused[-1].reason
        # Reset closes the links; Connect again brings the controller back with START_UP.
        w.submit(rq.Reset())
        assert w.state is State.IDLE
        w.stop()


def test_emergency_from_another_thread_while_tracking(suite, classical_segmenter):
    w = _worker(suite, classical_segmenter, synchronous=False).start()
    try:
        for r in guided_requests(SC):
            w.submit(r)
        assert w.wait_until_idle(120)
        assert w.state is State.TRACKING
        t0 = time.monotonic()
        threading.Thread(target=w.emergency, args=("button",)).start()
        while suite.robot.state != "EMERGENCY" and time.monotonic() - t0 < 5:
            time.sleep(0.01)
        assert suite.robot.state == "EMERGENCY"
        deadline = time.monotonic() + 5
        while w.state is not State.EMERGENCY and time.monotonic() < deadline:
            time.sleep(0.01)
        assert w.state is State.EMERGENCY
        q = suite.robot.truth().q_real
        time.sleep(0.5)
        assert suite.robot.truth().q_real == q, "nothing moves after EMERGENCY"
    finally:
        w.stop()
