"""OpenIGTLink framing and the robot contract's vocabulary (/work/shared/robot-igtl.md, docs/robot.md).

Messages are pyigtl's own classes (``StringMessage``, ``TransformMessage``; header version 1, as
OpenIGTLink v2); this module only reads and writes whole messages on a blocking socket, so the
controller and the client control their own threads and timeouts.
"""

from __future__ import annotations

import json
import socket
import struct
from dataclasses import dataclass
from typing import Any, Final, Literal, TypeAlias

import numpy as np
import pyigtl
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray

DEFAULT_PORT: Final = 18944
HEADER_SIZE: Final = pyigtl.MessageBase.IGTL_HEADER_SIZE
#: Bodies above this are refused as malformed (the largest message in the contract is ~2 kB).
MAX_BODY_BYTES: Final = 1 << 20

State = Literal["START_UP", "CALIBRATION", "PLANNING", "TARGETING", "MOVE_TO_TARGET", "MANUAL", "STOP", "EMERGENCY"]
STATES: Final[tuple[str, ...]] = (
    "START_UP", "CALIBRATION", "PLANNING", "TARGETING", "MOVE_TO_TARGET", "MANUAL", "STOP", "EMERGENCY",
)
Reason = Literal["unknownCommand", "wrongState", "outOfLimits", "unreachable", "busy", "emergency", "notRegistered"]
REASONS: Final[tuple[str, ...]] = (
    "unknownCommand", "wrongState", "outOfLimits", "unreachable", "busy", "emergency", "notRegistered",
)
#: Command prefixes of ``<PREFIX>_<id>`` device names and the message type each must carry.
COMMAND_TYPES: Final[dict[str, str]] = {
    "CMD": "STRING", "CLB": "TRANSFORM", "TGT": "TRANSFORM", "JOINTS": "STRING", "INSERT": "STRING",
    "REREF": "STRING", "NPOS": "TRANSFORM", "SIM": "STRING",
}


class WireError(Exception):
    """The byte stream is not valid OpenIGTLink (bad header, oversize body, closed mid-message)."""


class ConnectionClosed(WireError):  # noqa: N818
    """The peer closed the connection."""


@dataclass
class RawMessage:
    """A message of a type pyigtl does not know (kept so it can be refused by name)."""

    device_name: str
    message_type: str
    timestamp: float


#: A pyigtl message (StringMessage, TransformMessage, ...) or a :class:`RawMessage` (pyigtl is untyped).
IncomingMessage: TypeAlias = Any


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            if buf:
                raise WireError(f"connection closed after {len(buf)} of {n} bytes of a message")
            raise ConnectionClosed("connection closed by peer")
        buf += chunk
    return bytes(buf)


def read_message(sock: socket.socket) -> IncomingMessage:
    """Block until one whole message arrives; socket timeouts propagate as ``TimeoutError``."""
    header = _recv_exact(sock, HEADER_SIZE)
    try:
        fields = pyigtl.MessageBase.parse_header(header)
    except (struct.error, UnicodeDecodeError) as exc:
        raise WireError(f"bad OpenIGTLink header: {exc}") from exc
    size = int(fields["body_size"])
    if size > MAX_BODY_BYTES:
        raise WireError(f"message {fields['device_name']!r} body of {size} bytes exceeds {MAX_BODY_BYTES}")
    body = _recv_exact(sock, size) if size else b""
    msg = pyigtl.MessageBase.create_message(fields["message_type"])
    if msg is None:
        return RawMessage(fields["device_name"], fields["message_type"], fields["timestamp"])
    try:
        msg.unpack(fields, body)
    except Exception as exc:  # pyigtl raises struct.error, ValueError, TypeError on bad bodies
        raise WireError(f"cannot unpack {fields['message_type']} {fields['device_name']!r}: {exc}") from exc
    return msg


def string_message(device_name: str, text: str) -> pyigtl.StringMessage:
    if len(device_name) > 20:
        raise ValueError(f"device name {device_name!r} is longer than OpenIGTLink's 20 bytes")
    return pyigtl.StringMessage(text, device_name=device_name)


def json_message(device_name: str, body: dict[str, Any]) -> pyigtl.StringMessage:
    return string_message(device_name, json.dumps(body, separators=(",", ":")))


def transform_message(device_name: str, T: ArrayLike) -> pyigtl.TransformMessage:
    if len(device_name) > 20:
        raise ValueError(f"device name {device_name!r} is longer than OpenIGTLink's 20 bytes")
    return pyigtl.TransformMessage(np.asarray(T, dtype=np.float64), device_name=device_name)


def pack(*messages: pyigtl.MessageBase) -> bytes:
    """Concatenate packed messages (sent with one ``sendall`` so a batch is never interleaved)."""
    return b"".join(m.pack() for m in messages)


def orthonormalize(T: ArrayLike) -> FloatArray:
    """Nearest rigid transform (TRANSFORM bodies are float32; re-orthonormalise the rotation by SVD)."""
    A = np.array(T, dtype=np.float64).reshape(4, 4)
    U, _, Vt = np.linalg.svd(A[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    A[:3, :3] = R
    A[3] = [0.0, 0.0, 0.0, 1.0]
    return A


def split_device_name(name: str) -> tuple[str, str | None]:
    """``"CMD_12"`` → ``("CMD", "12")``; a name without ``_<id>`` → ``(name, None)``."""
    prefix, sep, ident = name.partition("_")
    if not sep or not ident:
        return name, None
    return prefix, ident


def message_text(msg: IncomingMessage) -> str:
    """The text a command carries, as echoed in ``ACK_<id>`` (TRANSFORM: the 4×4 as a JSON array)."""
    if isinstance(msg, pyigtl.StringMessage):
        return str(msg.string)
    if isinstance(msg, pyigtl.TransformMessage):
        return json.dumps(np.asarray(msg.matrix, dtype=np.float64).round(6).tolist())
    return ""
