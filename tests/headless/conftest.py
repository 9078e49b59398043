"""Headless procedure tests: the real procedure over the real links against the simulated suite."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def classical_segmenter():
    from tracker_core.segmentation import load_segmenter

    return load_segmenter("classical")
