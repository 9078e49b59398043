"""Append-only procedure log: one JSON object per line, flushed and fsync'ed per event.

A session can be replayed from it (:func:`read_log`). Nothing is ever rewritten: a new session appends to a
new file; opening an existing file appends after its last complete line.
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path
from typing import Any

from .events import Event


class ProcedureLog:
    """Subscriber that appends every event to ``path``."""

    def __init__(self, path: str | os.PathLike[str], fsync: bool = True) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fsync = fsync
        self._lock = threading.Lock()
        self._f = open(self.path, "a", encoding="utf-8")

    def __call__(self, event: Event) -> None:
        self.write(event.to_json())

    def write(self, record: dict[str, Any]) -> None:
        line = json.dumps(record, separators=(",", ":"), default=_default)
        with self._lock:
            if self._f.closed:
                return
            self._f.write(line + "\n")
            self._f.flush()
            if self._fsync:
                os.fsync(self._f.fileno())

    def close(self) -> None:
        with self._lock:
            if not self._f.closed:
                self._f.close()


def _default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


def read_log(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """All complete records of a log; a torn last line (power loss mid-write) is skipped, not fatal."""
    out: list[dict[str, Any]] = []
    with open(path, encoding="utf-8") as f:
        lines = f.readlines()
    for n, line in enumerate(lines, start=1):
        if not line.endswith("\n"):
            break  # torn final line
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: line {n} is not valid JSON ({exc.msg})") from exc
    return out
