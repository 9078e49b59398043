"""The scanner link's exception tree (shared/access-i.md).

``ScannerError`` is the root; every failure of a call or of the image stream is one of:

* ``ScannerRefused(reason)`` — the scanner answered, and said no (``result.success == false``);
* ``ScannerTimeout`` — no answer within the call's timeout (2 s, 8 s for start/stop);
* ``ScannerProtocolError`` — an answer that breaks the contract (not JSON, no envelope, a frame with
  broken geometry or a data size that does not match ``rows × columns``);
* ``ScannerDisconnected`` — the connection could not be made or was lost.
"""

from __future__ import annotations


class ScannerError(Exception):
    """Any failure of the scanner link."""


class ScannerRefused(ScannerError):  # noqa: N818 (names fixed by the contract docs)
    """The scanner refused an operation; ``reason`` is its code-like reason (e.g. ``clientInControl``)."""

    def __init__(self, reason: str, call: str = "", message: str = "") -> None:
        self.reason = reason
        self.call = call
        text = f"{call}: refused by the scanner ({reason})" if call else f"refused by the scanner ({reason})"
        if message:
            text += f": {message}"
        super().__init__(text)


class ScannerTimeout(ScannerError):  # noqa: N818
    """No answer (or no frame) within the allowed time."""


class ScannerProtocolError(ScannerError):
    """A reply or frame that does not follow the Access-i contract; the message names what is wrong."""


class FrameError(ScannerProtocolError):
    """An image frame that must not be used. ``reason`` is a short code for counting rejections."""

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(f"frame rejected ({reason}): {message}")


class ScannerDisconnected(ScannerError):  # noqa: N818
    """The scanner could not be reached, or the connection (HTTP or image websocket) was lost."""
