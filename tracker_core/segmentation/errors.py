"""The segmentation package's error and the kind check shared by all segmenters."""

from __future__ import annotations

from .model import KIND_CHANNEL, KINDS


class SegmenterError(RuntimeError):
    """A segmenter that cannot be loaded or used: names the file (if any) and what is wrong."""


def check_kind(kind: str) -> str:
    """``kind`` if it is ``"axial"`` or ``"refined"``, else a :class:`SegmenterError`."""
    if kind not in KIND_CHANNEL:
        raise SegmenterError(f"kind must be one of {list(KINDS)}, got {kind!r}")
    return kind
