"""Who may act: several browsers may watch, one controls. The first browser to connect while nobody holds
control gets it; any browser may take it ("Take control"), which leaves the previous holder view-only.
EMERGENCY is not gated (every browser can stop the robot). No viser here."""

from __future__ import annotations

import threading


class ControlArbiter:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._holder: int | None = None

    @property
    def holder(self) -> int | None:
        with self._lock:
            return self._holder

    def is_controller(self, client_id: int | None) -> bool:
        """True for the holder; ``None`` (the server acting for itself, e.g. a test) always may."""
        if client_id is None:
            return True
        with self._lock:
            return self._holder == client_id

    def take(self, client_id: int) -> int | None:
        """Give control to ``client_id``; returns the previous holder (None if there was none)."""
        with self._lock:
            prev, self._holder = self._holder, client_id
            return prev

    def offer(self, client_id: int) -> bool:
        """Give control to ``client_id`` only if nobody holds it; True if it now holds control."""
        with self._lock:
            if self._holder is None:
                self._holder = client_id
            return self._holder == client_id

    def release(self, client_id: int) -> bool:
        """``client_id`` gives control up (or disconnects); True if it held control."""
        with self._lock:
            if self._holder == client_id:
                self._holder = None
                return True
            return False
