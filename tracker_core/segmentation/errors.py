"""The segmentation package's error, the kind check shared by all segmenters, and weight files' digests."""

from __future__ import annotations

import hashlib
from pathlib import Path

from .model import KIND_CHANNEL, KINDS


class SegmenterError(RuntimeError):
    """A segmenter that cannot be loaded or used: names the file (if any) and what is wrong."""


def check_kind(kind: str) -> str:
    """``kind`` if it is ``"axial"`` or ``"refined"``, else a :class:`SegmenterError`."""
    if kind not in KIND_CHANNEL:
        raise SegmenterError(f"kind must be one of {list(KINDS)}, got {kind!r}")
    return kind


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes (hex): which weight file a segmenter came from."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
