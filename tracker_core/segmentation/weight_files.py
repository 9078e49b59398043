"""Weight files of the segmentation package: read safely (``torch.load(weights_only=True)``, never unpickled) and
identified by digest."""

from __future__ import annotations

import hashlib
import pickle
import zipfile
from pathlib import Path

import torch
from torch import nn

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


def read_refiner_file(p: Path, fmt: str, version: int, what: str, net: nn.Module) -> dict[str, object]:
    """Read a refiner weight file (``torch.load(weights_only=True)``), check its format and version, load its
    ``state_dict`` into ``net`` (strict, finite) and return the file's dictionary; a :class:`SegmenterError`
    naming the file and what is wrong otherwise. ``what`` names the kind of file in the messages."""
    blob = torch_load(p, what)
    if not isinstance(blob, dict) or blob.get("format") != fmt:
        got = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise SegmenterError(f"{p}: 'format' is {got!r}, expected {fmt!r} (not a {what} file)")
    if blob.get("format_version") != version:
        raise SegmenterError(f"{p}: format_version {blob.get('format_version')!r} is not supported "
                             f"(expected {version})")
    state = blob.get("state_dict")
    if not isinstance(state, dict):
        raise SegmenterError(f"{p}: missing or malformed 'state_dict'")
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        raise SegmenterError(f"{p}: weights do not match the {what}'s architecture: "
                             f"{' '.join(lines[:3])[:400]}") from exc
    for k, v in net.state_dict().items():
        if not torch.all(torch.isfinite(v)):
            raise SegmenterError(f"{p}: tensor {k!r} contains NaN or infinite values")
    sha = blob.get("segmenter_sha256")
    if not isinstance(sha, str) or len(sha) != 64:
        raise SegmenterError(f"{p}: 'segmenter_sha256' must be a 64-digit hex digest, got {sha!r}")
    return blob
