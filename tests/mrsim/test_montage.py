"""``needle-console sim montage`` writes a real PNG grid with the physical needle drawn over the tiles."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from console.cli import main


@pytest.mark.slow
def test_montage_writes_overlay_and_raw_png(tmp_path: Path) -> None:
    import cv2

    out = tmp_path / "m.png"
    assert main(["sim", "montage", "--out", str(out), "--labels"]) == 0
    over = cv2.imread(str(out))
    raw = cv2.imread(str(tmp_path / "m_raw.png"))
    assert over is not None and raw is not None
    assert over.shape == raw.shape == (4 * 192, 10 * 192, 3)
    # the needle is drawn in green and the label outline in red on the overlay only
    green = (over[:, :, 1] > 150) & (over[:, :, 0] < 120) & (over[:, :, 2] < 120)
    red = (over[:, :, 2] > 200) & (over[:, :, 1] < 100)
    assert green.sum() > 500 and red.sum() > 500
    raw_green = (raw[:, :, 1] > 150) & (raw[:, :, 0] < 120) & (raw[:, :, 2] < 120)
    assert raw_green.sum() < 50
    # real image content: tissue, air and needle voids all present
    g = raw[:, :, 0].astype(float)
    assert np.percentile(g, 95) > 150 and np.percentile(g, 5) < 30


def test_montage_refuses_a_non_png_path(tmp_path: Path) -> None:
    assert main(["sim", "montage", "--out", str(tmp_path / "m.jpg")]) == 2
