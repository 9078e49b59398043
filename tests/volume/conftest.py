"""Fixtures: small oblique volumes and series written from them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tracker_core.geometry import rotation_about_axis
from tracker_core.volume import Volume


def oblique_volume(shape_kji: tuple[int, int, int] = (6, 5, 7), seed: int = 0) -> Volume:
    """Integer-valued, anisotropic, obliquely oriented volume with a right-handed voxel frame."""
    rng = np.random.default_rng(seed)
    R = rotation_about_axis([0.3, -0.5, 0.8], 0.61) @ rotation_about_axis([1, 0, 0], 0.25)
    arr = rng.integers(0, 4000, size=shape_kji).astype(np.int16)
    return Volume.from_axes(arr, [-31.25, 17.5, 42.125], [0.8, 1.1, 2.3], R)


@pytest.fixture
def volume() -> Volume:
    return oblique_volume()


@pytest.fixture
def series(tmp_path: Path, volume: Volume) -> list[Path]:
    return volume.to_dicom(tmp_path / "series")
