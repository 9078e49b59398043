"""The operator's picks before they become requests: the pending target and entry (patient LPS mm), the
measuring points, and which of them a click on a slice sets. Thread-safe (viser runs callbacks in a pool).
No viser here."""

from __future__ import annotations

import threading
from typing import Literal

import numpy as np

PickMode = Literal["target", "entry", "measure"]
PICK_MODES: tuple[PickMode, ...] = ("target", "entry", "measure")


class Selection:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._mode: PickMode = "target"
        self._target: np.ndarray | None = None
        self._entry: np.ndarray | None = None
        self._measure: list[np.ndarray] = []
        self.version = 0

    def _bump(self) -> None:
        self.version += 1

    @property
    def mode(self) -> PickMode:
        with self._lock:
            return self._mode

    @mode.setter
    def mode(self, m: PickMode) -> None:
        if m not in PICK_MODES:
            raise ValueError(f"pick mode must be one of {PICK_MODES}, got {m!r}")
        with self._lock:
            self._mode = m
            self._bump()

    @property
    def target(self) -> np.ndarray | None:
        with self._lock:
            return None if self._target is None else self._target.copy()

    @property
    def entry(self) -> np.ndarray | None:
        with self._lock:
            return None if self._entry is None else self._entry.copy()

    @property
    def measure(self) -> list[np.ndarray]:
        with self._lock:
            return [p.copy() for p in self._measure]

    def measured_mm(self) -> float | None:
        """Distance between the two measuring points in mm (None until two are placed)."""
        m = self.measure
        return float(np.linalg.norm(m[1] - m[0])) if len(m) == 2 else None

    @staticmethod
    def _point(p: object, name: str) -> np.ndarray:
        a = np.asarray(p, dtype=np.float64).reshape(-1)
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: expected 3 finite patient LPS mm coordinates, got {p!r}")
        return a

    def set_target(self, p: object) -> None:
        a = self._point(p, "target")
        with self._lock:
            self._target = a
            self._bump()

    def set_entry(self, p: object | None) -> None:
        a = None if p is None else self._point(p, "entry")
        with self._lock:
            self._entry = a
            self._bump()

    def add_measure(self, p: object) -> None:
        """Add a measuring point; a third point starts a new measurement."""
        a = self._point(p, "measuring point")
        with self._lock:
            self._measure = [a] if len(self._measure) >= 2 else [*self._measure, a]
            self._bump()

    def clear_measure(self) -> None:
        with self._lock:
            self._measure = []
            self._bump()

    def pick(self, p: object, modifier: str | None = None) -> PickMode:
        """Apply a click at ``p``: shift-click always sets the entry; otherwise the current mode decides."""
        mode: PickMode = "entry" if modifier == "shift" else self.mode
        if mode == "target":
            self.set_target(p)
        elif mode == "entry":
            self.set_entry(p)
        else:
            self.add_measure(p)
        return mode
