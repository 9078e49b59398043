"""The single-thread websocket client of the image stream: over TLS against the simulated scanner, and against
small servers for what the simulator never does (fragmented messages, pings, a peer that goes silent)."""

from __future__ import annotations

import base64
import hashlib
import socket
import threading
import time
from collections.abc import Callable, Iterator

import pytest
from websockets.sync.server import ServerConnection, serve

from tracker_core.scanner import AccessIClient, simulator_licence_path
from tracker_core.scanner.sim_server import SimulatedScanner
from tracker_core.scanner.websocket_client import WebSocketClosedError, WebSocketConnection

pytestmark = pytest.mark.timeout(60)


def _stream_url(client: AccessIClient) -> str:
    assert client.session_id is not None
    return f"{client.ws_url}?sessionId={client.session_id}"


def _ours(threads: object) -> set[threading.Thread]:
    """Threads other than the simulated scanner's own (its render pool starts with the scan)."""
    return {t for t in threads if not t.name.startswith("simscanner")}  # type: ignore[attr-defined]


def test_over_tls_it_receives_frames_and_starts_no_thread_of_its_own(sim: SimulatedScanner,
                                                                    client: AccessIClient) -> None:
    # OpenSSL forbids two threads in one TLS session; websockets.sync reads in a thread of its own while
    # writing from others. This client must do everything in the caller's thread.
    client.register(simulator_licence_path())
    before = threading.enumerate()
    ws = WebSocketConnection(_stream_url(client), client.ssl_context, max_size=64 * 2**20)
    try:
        assert ws.open
        client.connect_image_service()
        client.set_image_format("raw16bit")
        client.request_control()
        client.start(client.find_template(interactive=True).id)
        msg = ws.recv(5.0)
        assert isinstance(msg, str) and '"imageStream"' in msg
        assert _ours(threading.enumerate()) == _ours(before)
    finally:
        ws.close()
        client.stop()
    assert not ws.open
    with pytest.raises(WebSocketClosedError, match="closed by this client"):
        ws.recv(0.1)


def test_a_refused_handshake_names_the_refusal(sim: SimulatedScanner) -> None:
    # The simulator refuses (close before accept: HTTP 403) a websocket without a registered session.
    from tracker_core.scanner.tls import client_ssl_context

    with pytest.raises(WebSocketClosedError, match=r"refused.*403"):
        WebSocketConnection(f"{sim.ws_url}?sessionId=nobody", client_ssl_context(sim.cert_path))


def test_an_untrusted_certificate_is_refused(sim: SimulatedScanner) -> None:
    import ssl

    with pytest.raises(ssl.SSLCertVerificationError):
        WebSocketConnection(f"{sim.ws_url}?sessionId=x", ssl.create_default_context())


@pytest.fixture()
def ws_server() -> Iterator[Callable[[Callable[[ServerConnection], None]], str]]:
    """Starts a plain websocket server with the handler the test gives; returns its URL."""
    servers = []

    def start(handler: Callable[[ServerConnection], None]) -> str:
        server = serve(handler, "127.0.0.1", 0)
        servers.append(server)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        return f"ws://127.0.0.1:{server.socket.getsockname()[1]}/SRC"

    yield start
    for s in servers:
        s.shutdown()


def test_fragmented_messages_are_reassembled(ws_server: Callable[..., str]) -> None:
    def handler(ws: ServerConnection) -> None:
        ws.send(["{\"a\": ", "1, ", "\"b\": 2}"])  # one text message in three frames
        ws.send([b"\x00\x01", b"\x02"])
        ws.send("whole")
        time.sleep(1.0)

    ws = WebSocketConnection(ws_server(handler))
    try:
        assert [ws.recv(2.0), ws.recv(2.0), ws.recv(2.0)] == ['{"a": 1, "b": 2}', b"\x00\x01\x02", "whole"]
        assert ws.recv(0.1) is None  # nothing more: a timeout, not an error
    finally:
        ws.close()


def test_the_peers_pings_are_answered_and_its_close_is_reported(ws_server: Callable[..., str]) -> None:
    answered = threading.Event()

    def handler(ws: ServerConnection) -> None:
        if ws.ping().wait(2.0):  # the pong comes from the client's recv loop
            answered.set()
        ws.send("after the ping")
        ws.close(code=4001, reason="scanner shutting down")

    ws = WebSocketConnection(ws_server(handler))
    assert ws.recv(3.0) == "after the ping"
    with pytest.raises(WebSocketClosedError, match=r"closed by the peer.*4001.*scanner shutting down"):
        ws.recv(3.0)
    assert answered.is_set()
    ws.close()


def test_keepalive_pings_a_quiet_peer_and_keeps_the_connection(ws_server: Callable[..., str]) -> None:
    def handler(ws: ServerConnection) -> None:
        time.sleep(1.5)  # quiet, but the server's protocol answers the client's pings
        ws.send("still here")

    ws = WebSocketConnection(ws_server(handler), ping_interval_s=0.2, ping_timeout_s=0.5)
    try:
        assert ws.recv(3.0) == "still here"
        assert ws._ping_seq >= 3  # it did ping while the peer was quiet
    finally:
        ws.close()


@pytest.fixture()
def raw_peer() -> Iterator[Callable[..., str]]:
    """A peer that completes the opening handshake, sends the bytes the test gives (``delay_s`` later), and
    then never answers anything, pings included: faults no real websocket server makes (a scanner host that
    vanished without closing TCP, a broken frame), so a raw socket plays it. Returns its URL."""
    srv = socket.create_server(("127.0.0.1", 0))
    conns: list[socket.socket] = []

    def start(after_handshake: bytes, delay_s: float = 0.0) -> str:
        def serve_once() -> None:
            c, _ = srv.accept()
            conns.append(c)
            req = b""
            while b"\r\n\r\n" not in req:
                req += c.recv(4096)
            key = next(line.split(b":", 1)[1].strip() for line in req.split(b"\r\n")
                       if line.lower().startswith(b"sec-websocket-key:"))
            accept = base64.b64encode(hashlib.sha1(key + b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11").digest())
            c.sendall(b"HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                      b"Sec-WebSocket-Accept: " + accept + b"\r\n\r\n")
            time.sleep(delay_s)
            c.sendall(after_handshake)

        threading.Thread(target=serve_once, daemon=True).start()
        return f"ws://127.0.0.1:{srv.getsockname()[1]}/SRC"

    yield start
    for c in conns:
        c.close()
    srv.close()


def test_a_peer_that_goes_silent_is_treated_as_lost(raw_peer: Callable[..., str]) -> None:
    ws = WebSocketConnection(raw_peer(b""), ping_interval_s=0.2, ping_timeout_s=0.3)
    t0 = time.monotonic()
    with pytest.raises(WebSocketClosedError, match="keepalive: no answer to a ping"):
        while time.monotonic() - t0 < 5.0:
            ws.recv(0.1)
    assert not ws.open


def test_a_text_message_that_is_not_utf8_fails_the_connection_clearly(raw_peer: Callable[..., str]) -> None:
    # Unmasked server frames, sent after the handshake: FIN + text, 2 bytes, 0xFF 0xFE (never valid UTF-8),
    # then a valid one in the same write.
    ws = WebSocketConnection(raw_peer(b"\x81\x02\xff\xfe" + b"\x81\x02ok", delay_s=0.3))
    assert ws.open
    with pytest.raises(WebSocketClosedError, match=r"not UTF-8 \(invalid start byte at byte 0\)"):
        ws.recv(2.0)  # the valid message after the broken one is not delivered either
    assert not ws.open
    with pytest.raises(WebSocketClosedError, match="not UTF-8"):
        ws.recv(0.1)


def test_invalid_keepalive_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="ping_interval_s"):
        WebSocketConnection("ws://127.0.0.1:9/SRC", ping_interval_s=0.0)
