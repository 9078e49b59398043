"""Weight files of the segmentation package: read safely (``torch.load(weights_only=True)``, never unpickled) and
identified by digest."""

from __future__ import annotations

import hashlib
import pickle
import zipfile
from pathlib import Path

import torch

from .errors import SegmenterError


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes (hex): which weight file a segmenter came from."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def torch_load(p: Path, what: str = "") -> object:
    """The object in torch weight file ``p`` (tensors and plain containers only); a :class:`SegmenterError`
    naming the file if it is missing or unreadable. ``what`` names the kind of file (``"tip refiner"``)."""
    if not p.is_file():
        raise SegmenterError(f"{p}: {what + ' ' if what else ''}weight file not found")
    try:
        return torch.load(p, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, zipfile.BadZipFile, ValueError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise SegmenterError(f"{p}: not a readable torch weight file (corrupted or truncated?): {first}") from exc
