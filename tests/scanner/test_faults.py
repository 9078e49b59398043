"""Faults on the scanner link: each is reported clearly, the client recovers where it can, nothing hangs."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator

import httpx
import pytest
from websockets.sync.server import serve

from tracker_core.scanner import (
    AccessIClient,
    ImageStream,
    ScannerDisconnected,
    ScannerRefused,
    ScannerTimeout,
    simulator_licence_path,
)
from tracker_core.scanner.sim_server import SimulatedScanner
from tracker_core.scanner.tls import client_ssl_context

from .conftest import make_client

pytestmark = pytest.mark.timeout(60)


def inject(sim: SimulatedScanner, **fault: object) -> None:
    r = httpx.post(f"{sim.base_url}/SRC/v2/product/simulation/injectFault", json=fault,
                   verify=client_ssl_context(sim.cert_path)).json()
    assert r["result"]["success"], r


def scanning(c: AccessIClient, fmt: str = "raw16bit") -> ImageStream:
    c.register(simulator_licence_path())
    stream = c.open_image_stream(fmt, backoff_initial_s=0.05, backoff_max_s=0.2)
    c.request_control()
    c.start(c.find_template(interactive=True).id)
    stream.get(5.0)
    return stream


def test_second_client_is_refused_control(sim: SimulatedScanner, client: AccessIClient) -> None:
    client.register(simulator_licence_path())
    client.request_control()
    other = make_client(sim)
    try:
        other.register(simulator_licence_path())
        with pytest.raises(ScannerRefused) as ei:
            other.request_control()
        assert ei.value.reason == "clientInControl" and "hostControl/requestControl" in str(ei.value)
        assert other.host_control_state().cannot_request_control_reason == "clientInControl"
        client.release_control()
        other.request_control()  # recovers once control is free
    finally:
        other.close()


def test_injected_refusal_then_recovery(sim: SimulatedScanner, client: AccessIClient) -> None:
    client.register(simulator_licence_path())
    inject(sim, kind="refuse", service="hostControl", call="requestControl", reason="clientInControl")
    with pytest.raises(ScannerRefused, match="clientInControl"):
        client.request_control()
    client.request_control()


def test_a_slow_reply_times_out_and_the_next_call_works(sim: SimulatedScanner) -> None:
    c = make_client(sim, timeout_s=0.3)
    try:
        inject(sim, kind="delay", ms=1500, service="remote", call="getVersion")
        t0 = time.monotonic()
        with pytest.raises(ScannerTimeout, match="remote/getVersion"):
            c.version()
        assert time.monotonic() - t0 < 1.4  # gave up at its own timeout, did not wait for the reply
        assert c.version() == "2.0"
    finally:
        c.close()


def test_dropped_frames_are_counted_and_the_stream_goes_on(sim: SimulatedScanner, client: AccessIClient) -> None:
    stream = scanning(client)
    inject(sim, kind="dropFrames", count=3)
    deadline = time.monotonic() + 5.0
    while stream.stats.missed < 3 and time.monotonic() < deadline:
        stream.get(2.0)
    assert stream.stats.missed == 3
    assert any(e.kind == "missed" for e in stream.events())
    stream.get(2.0)


def test_disconnect_mid_scan_is_reported_and_the_stream_reconnects(sim: SimulatedScanner,
                                                                   client: AccessIClient) -> None:
    stream = scanning(client)
    inject(sim, kind="disconnect", refuse_s=0.3)
    deadline = time.monotonic() + 10.0
    while stream.stats.reconnects < 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    s = stream.stats
    assert s.disconnects >= 1 and s.reconnects >= 1 and s.connect_failures >= 1  # refused while down, then back
    assert any(e.kind == "disconnected" for e in stream.events())
    stream.drain()
    f = stream.get(5.0)  # frames flow again after re-subscribing
    assert f.image.size > 0


@pytest.mark.parametrize(("mode", "reason"), [("malformedJson", "malformedJson"), ("wrongSize", "wrongSize"),
                                              ("brokenGeometry", "brokenGeometry")])
def test_broken_frames_are_rejected_never_used(sim: SimulatedScanner, client: AccessIClient, mode: str,
                                               reason: str) -> None:
    stream = scanning(client)
    sim.corrupt_next_frames(mode, 2)
    deadline = time.monotonic() + 5.0
    while stream.stats.rejected.get(reason, 0) < 2 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert stream.stats.rejected == {reason: 2}
    stream.drain()
    good = stream.get(2.0)
    assert good.image.shape == good.raw.shape  # the stream goes on with good frames


def test_scanner_gone_is_a_clear_disconnect(sim: SimulatedScanner) -> None:
    c = AccessIClient(f"https://127.0.0.1:{_free_port()}", ca_file=sim.cert_path, connect_retries=1,
                      backoff_initial_s=0.01)
    with pytest.raises(ScannerDisconnected, match="cannot reach the scanner"):
        c.is_active()
    c.close()


def test_stream_that_cannot_connect_fails_fast() -> None:
    s = ImageStream(f"ws://127.0.0.1:{_free_port()}/SRC", "x", None, backoff_initial_s=0.05)
    with pytest.raises(ScannerDisconnected, match="did not connect"):
        s.start(wait_connected_s=0.3)
    with pytest.raises(ScannerDisconnected):
        s.get(0.2)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture()
def raw_ws_server() -> Iterator[tuple[str, list[str]]]:
    """A tiny websocket server that sends whatever the test queues (faults the real server cannot make)."""
    outbox: list[str] = []
    ready = threading.Event()

    def handler(ws) -> None:  # type: ignore[no-untyped-def]
        ready.set()
        sent = 0
        while True:
            if sent < len(outbox):
                ws.send(outbox[sent])
                sent += 1
            else:
                time.sleep(0.01)

    with serve(handler, "127.0.0.1", 0) as server:
        t = threading.Thread(target=server.serve_forever, daemon=True)
        t.start()
        yield f"ws://127.0.0.1:{server.socket.getsockname()[1]}/SRC", outbox
        server.shutdown()


def test_garbage_and_foreign_messages_do_not_break_the_stream(raw_ws_server: tuple[str, list[str]]) -> None:
    from .test_frames import _message

    url, outbox = raw_ws_server
    s = ImageStream(url, "sid", None)
    s.start(2.0)
    try:
        good, _, _ = _message()
        outbox.extend(["\x00\x01binary-ish", json.dumps({"service": "product/tracking", "request": "coils",
                                                         "response": {"value": {"coils": []}}}),
                       json.dumps({"service": "product/image", "request": "imageStream", "response": {}}), good])
        f = s.get(3.0)
        assert f.instance_number == 7
        st = s.stats
        assert st.rejected == {"malformedJson": 1, "missingField": 1} and st.ignored == 1 and st.accepted == 1
    finally:
        s.stop()


def test_start_has_its_own_longer_timeout(sim: SimulatedScanner) -> None:
    c = make_client(sim, timeout_s=0.2, start_stop_timeout_s=0.6)
    try:
        c.register(simulator_licence_path())
        c.request_control()
        rt = c.find_template(interactive=True)
        inject(sim, kind="delay", ms=400, service="templateExecution", call="start")
        c.start(rt.id)  # 0.4 s is within start's 0.6 s, though beyond the 0.2 s of other calls
        c.stop()
        inject(sim, kind="delay", ms=1500, service="templateExecution", call="stop")
        with pytest.raises(ScannerTimeout, match="templateExecution/stop"):
            c.stop()
    finally:
        c.close()


def test_scanner_going_away_mid_scan_is_reported_without_hanging() -> None:
    from tracker_core.scanner.sim_render import VolumeResliceRenderer, ellipsoid_phantom
    from tracker_core.scanner.sim_server import SimScannerConfig

    sim = SimulatedScanner(VolumeResliceRenderer(ellipsoid_phantom((8, 32, 32), 6.0)),
                           config=SimScannerConfig(port=0, ws_port=0, slice_period_s=0.02)).start()
    c = make_client(sim, connect_retries=1, backoff_initial_s=0.01)
    try:
        stream = scanning(c)
        sim.stop()
        deadline = time.monotonic() + 5.0
        while stream.stats.disconnects < 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert stream.stats.disconnects >= 1 and not stream.connected
        with pytest.raises(ScannerDisconnected):
            c.execution_state()
        stream.drain()
        with pytest.raises(ScannerTimeout):  # still trying to reconnect: no frame, no hang
            stream.get(0.3)
        assert stream.stats.connect_failures >= 1
    finally:
        c.close()
        sim.stop()
