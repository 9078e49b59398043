"""A tiny end-to-end run of ``needle-console train-refiners``: simulate, train, evaluate, write loadable files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from console.cli import main
from tracker_core.segmentation import DEFAULT_WEIGHTS, load_centre_refiner, load_tip_refiner
from tracker_core.segmentation.weight_files import file_sha256


def test_a_tiny_training_run_writes_both_refiners_and_their_cards(tmp_path: Path) -> None:
    rc = main(["train-refiners", "--n-train", "8", "--n-test", "4", "--epochs", "2", "--workers", "1",
               "--out", str(tmp_path)])
    assert rc == 0
    tip = load_tip_refiner(tmp_path / "tip_refiner.pt")
    centre = load_centre_refiner(tmp_path / "centre_refiner.pt")
    assert tip.segmenter_sha256 == centre.segmenter_sha256 == file_sha256(DEFAULT_WEIGHTS)
    assert tip.offset_range_mm[0] < tip.offset_range_mm[1] and centre.max_offset_mm > 0
    cards = (("tip_refiner", "TIP_REFINER_CARD.md", ("| offset table (as before) |", "| tip refiner |")),
             ("centre_refiner", "CENTRE_REFINER_CARD.md", ("| centroid (as before) |", "| centre refiner |")))
    for name, card, rows in cards:
        stats = json.loads((tmp_path / f"{name}_card.json").read_text())
        assert stats["n_train"] == 8 and stats["n_test"] == 4 and len(stats["history"]) == 2
        assert np.isfinite(stats["test_refiner"]["mae"]) and np.isfinite(stats["test_baseline"]["mae"])
        text = (tmp_path / card).read_text()
        assert all(r in text for r in rows), text
