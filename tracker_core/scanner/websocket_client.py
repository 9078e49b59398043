"""A client websocket that one thread alone drives: websockets' Sans-I/O protocol over a blocking socket.

Why not ``websockets.sync.client``: it reads the socket in a thread of its own (started before the opening
handshake) while the handshake request, keepalive pings and the close frame are written from others. Over
``wss://`` that is concurrent ``SSL_read`` / ``SSL_write`` on one TLS session, which OpenSSL does not
allow; CPython releases the GIL around both, so nothing serialises them. We saw it kill the whole process
("Fatal Python error: Segmentation fault" in an SSL write during the handshake while another thread was in
an SSL read) in a hit-rate benchmark run. An operator console must not be able to crash that way, so the
image stream owns its connection on one thread: reading, answering pings, keepalive pings and the close
handshake all happen in the caller's thread, in ``recv`` and ``close``.

Messages fragmented over several frames are reassembled; a ping is answered by the protocol; when nothing
has arrived for ``ping_interval_s`` a ping is sent, and a connection silent for ``ping_timeout_s`` more is
treated as lost (a scanner that vanished without closing TCP).
"""

from __future__ import annotations

import collections
import contextlib
import socket
import ssl
import time

from websockets.client import ClientProtocol
from websockets.frames import CloseCode, Frame, Opcode
from websockets.protocol import State
from websockets.uri import parse_uri

USER_AGENT = "needle-console image stream (websockets Sans-I/O)"


class WebSocketClosedError(Exception):
    """The websocket ended (closed by the peer, lost, or failed the opening handshake); ``str`` says how."""


class WebSocketConnection:
    """One client websocket connection; not thread-safe by design (see the module's docstring).

    ``WebSocketConnection(url, ssl_context)`` connects and completes the opening handshake (or raises
    ``WebSocketClosedError`` / ``OSError`` / ``ssl.SSLError``); ``recv(timeout_s)`` returns the next message
    (``str`` for text, ``bytes`` for binary) or None when none arrived in time; ``close()`` ends it."""

    def __init__(self, url: str, ssl_context: ssl.SSLContext | None = None, *, open_timeout_s: float = 2.0,
                 max_size: int = 2**20, ping_interval_s: float = 20.0, ping_timeout_s: float = 20.0,
                 write_timeout_s: float = 2.0, recv_bufsize: int = 2**16) -> None:
        if ping_interval_s <= 0 or ping_timeout_s <= 0:
            raise ValueError(f"ping_interval_s and ping_timeout_s must be > 0, got {ping_interval_s}, "
                             f"{ping_timeout_s}")
        self.url = url
        self.ping_interval_s = ping_interval_s
        self.ping_timeout_s = ping_timeout_s
        self.write_timeout_s = write_timeout_s
        self.recv_bufsize = recv_bufsize
        self._messages: collections.deque[str | bytes] = collections.deque()
        self._fragments: list[bytes] = []
        self._fragment_opcode: Opcode | None = None
        self._closed_reason: str | None = None
        self._ping_sent_at: float | None = None
        self._ping_seq = 0
        self._closing = False
        uri = parse_uri(url)
        deadline = time.monotonic() + open_timeout_s
        raw = socket.create_connection((uri.host, uri.port), timeout=open_timeout_s)
        try:
            raw.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if uri.secure:
                ctx = ssl_context if ssl_context is not None else ssl.create_default_context()
                raw.settimeout(max(0.01, deadline - time.monotonic()))
                self._sock: socket.socket = ctx.wrap_socket(raw, server_hostname=uri.host)
            else:
                self._sock = raw
        except BaseException:
            raw.close()
            raise
        self._protocol = ClientProtocol(uri, max_size=max_size)
        self._last_rx = time.monotonic()
        try:
            self._handshake(deadline)
        except BaseException:
            self._sock.close()
            raise

    # ------------------------------------------------------------------------------ public
    @property
    def open(self) -> bool:
        return self._closed_reason is None and self._protocol.state is State.OPEN

    def recv(self, timeout_s: float) -> str | bytes | None:
        """The next message, or None if none arrived within ``timeout_s``; ``WebSocketClosedError`` once the
        connection has ended (messages received before the end are returned first)."""
        deadline = time.monotonic() + timeout_s
        while True:
            if self._messages:
                return self._messages.popleft()
            if self._closed_reason is not None:
                raise WebSocketClosedError(self._closed_reason)
            now = time.monotonic()
            self._keepalive(now)
            if self._closed_reason is not None:
                continue
            remaining = deadline - now
            if remaining <= 0:
                return None
            self._read_once(min(remaining, self.ping_interval_s))

    def close(self, timeout_s: float = 1.0) -> None:
        """Send a close frame (if open), wait up to ``timeout_s`` for the peer's, and close the socket.
        Never raises: the connection is being left either way."""
        self._closing = True
        try:
            if self._protocol.state is State.OPEN:
                self._protocol.send_close(1000)
                self._flush()
                deadline = time.monotonic() + timeout_s
                while self._protocol.state is not State.CLOSED and self._closed_reason is None:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        break
                    self._read_once(remaining)
        except (OSError, WebSocketClosedError):
            pass
        finally:
            self._end("closed by this client")

    # ------------------------------------------------------------------------------ internals
    def _handshake(self, deadline: float) -> None:
        request = self._protocol.connect()
        request.headers["User-Agent"] = USER_AGENT
        self._protocol.send_request(request)
        self._flush()
        while self._protocol.state is State.CONNECTING:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise WebSocketClosedError(f"no handshake answer from {self.url.split('?')[0]} in time")
            self._read_once(remaining)
            if self._closed_reason is not None and self._protocol.state is State.CONNECTING:
                break
        exc = self._protocol.handshake_exc
        if exc is not None:
            raise WebSocketClosedError(f"websocket handshake with {self.url.split('?')[0]} refused: {exc}") from exc
        if self._protocol.state is not State.OPEN:
            raise WebSocketClosedError(self._closed_reason or "websocket handshake did not complete")

    def _read_once(self, timeout_s: float) -> None:
        """Read what arrives within ``timeout_s`` (one ``recv``), feed it to the protocol, send what the
        protocol answers (pongs, the close handshake) and queue complete messages."""
        self._sock.settimeout(max(0.001, timeout_s))
        try:
            data = self._sock.recv(self.recv_bufsize)
        except (TimeoutError, ssl.SSLWantReadError):
            return
        except OSError as exc:
            self._end(f"connection lost: {exc}")
            return
        self._last_rx = time.monotonic()
        self._ping_sent_at = None
        if data:
            self._protocol.receive_data(data)
        else:
            self._protocol.receive_eof()
        events = self._protocol.events_received()  # the handshake's Response, then frames
        try:
            self._flush()
        except OSError as exc:
            self._end(f"connection lost: {exc}")
        for event in events:
            if isinstance(event, Frame):
                self._on_frame(event)
        if self._closed_reason is None and (not data or self._protocol.state is State.CLOSED):
            rcvd = self._protocol.close_rcvd
            if self._closing:
                why = "closed by this client"
            elif rcvd is None:
                why = "closed by the peer without a close frame"
            else:
                why = f"closed by the peer (code {rcvd.code}{': ' + rcvd.reason if rcvd.reason else ''})"
            self._end(why)

    def _on_frame(self, frame: Frame) -> None:
        if self._closed_reason is not None:
            return  # the connection failed on an earlier frame of the same read: nothing after it is used
        if frame.opcode in (Opcode.TEXT, Opcode.BINARY):
            self._fragment_opcode = frame.opcode
            self._fragments = [bytes(frame.data)]
        elif frame.opcode is Opcode.CONT and self._fragment_opcode is not None:
            self._fragments.append(bytes(frame.data))
        else:
            return  # ping (answered by the protocol), pong, close (handled by the protocol)
        if frame.fin:
            payload = b"".join(self._fragments)
            opcode, self._fragments, self._fragment_opcode = self._fragment_opcode, [], None
            if opcode is not Opcode.TEXT:
                self._messages.append(payload)
                return
            try:
                self._messages.append(payload.decode("utf-8"))
            except UnicodeDecodeError as exc:
                # RFC 6455 §8.1: a text message that is not UTF-8 fails the connection (close code 1007).
                self._protocol.fail(CloseCode.INVALID_DATA, "text message is not UTF-8")
                with contextlib.suppress(OSError):
                    self._flush()
                self._end(f"the peer sent a text message that is not UTF-8 ({exc.reason} at byte {exc.start})")

    def _keepalive(self, now: float) -> None:
        if self._protocol.state is not State.OPEN:
            return
        if self._ping_sent_at is not None:
            if now - self._ping_sent_at > self.ping_timeout_s:
                self._end(f"keepalive: no answer to a ping within {self.ping_timeout_s:.1f} s")
            return
        if now - self._last_rx >= self.ping_interval_s:
            self._ping_seq += 1
            self._protocol.send_ping(self._ping_seq.to_bytes(4, "big"))
            try:
                self._flush()
            except OSError as exc:
                self._end(f"connection lost: {exc}")
                return
            self._ping_sent_at = now

    def _flush(self) -> None:
        for chunk in self._protocol.data_to_send():
            if chunk:
                self._sock.settimeout(self.write_timeout_s)
                self._sock.sendall(chunk)
            else:  # end of the stream: half-close
                with contextlib.suppress(OSError):
                    self._sock.shutdown(socket.SHUT_WR)

    def _end(self, reason: str) -> None:
        if self._closed_reason is None:
            self._closed_reason = reason
        with contextlib.suppress(OSError):
            self._sock.close()
