"""Shared test fixtures."""

from __future__ import annotations

import os

# Keep numerical libraries from oversubscribing the 2-core CI machine.
os.environ.setdefault("OMP_NUM_THREADS", "2")
