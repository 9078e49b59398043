"""Which refiners the procedure's tracker gets: the shipped ones only with the segmenter they were trained for."""

from __future__ import annotations

from pathlib import Path

import pytest

from console.worker.procedure import BiopsyProcedure, ProcedureConfig
from tracker_core.segmentation import DEFAULT_TIP_REFINER, SegmenterError, load_segmenter


@pytest.fixture(scope="module")
def shipped_segmenter():
    return load_segmenter()


@pytest.mark.parametrize("kind", ["tip", "centre"])
def test_the_shipped_segmenter_gets_the_shipped_refiners(shipped_segmenter, kind: str) -> None:
    proc = BiopsyProcedure(ProcedureConfig())
    ref = proc.refiner_for(kind, shipped_segmenter)
    assert ref is not None and ref.segmenter_sha256 == shipped_segmenter.weights_sha256
    assert kind not in proc.refiner_notes


@pytest.mark.parametrize("kind, without", [("tip", "offset table alone"), ("centre", "masks' centroids")])
def test_another_segmenter_gets_no_refiner_and_says_why(kind: str, without: str) -> None:
    proc = BiopsyProcedure(ProcedureConfig())
    assert proc.refiner_for(kind, load_segmenter("classical")) is None
    assert "trained for the segmenter" in proc.refiner_notes[kind] and without in proc.refiner_notes[kind]


def test_a_refiner_named_for_the_wrong_segmenter_is_an_error(tmp_path: Path) -> None:
    proc = BiopsyProcedure(ProcedureConfig(tip_refiner=str(DEFAULT_TIP_REFINER)))
    with pytest.raises(SegmenterError, match="trained for the segmenter"):
        proc.refiner_for("tip", load_segmenter("classical"))
    missing = BiopsyProcedure(ProcedureConfig(centre_refiner=str(tmp_path / "nope.pt")))
    with pytest.raises(SegmenterError, match=r"nope\.pt: centre refiner weight file not found"):
        missing.refiner_for("centre", load_segmenter("classical"))


def test_the_refiners_can_be_switched_off(shipped_segmenter) -> None:
    proc = BiopsyProcedure(ProcedureConfig(tip_refiner="none", centre_refiner="none"))
    assert proc.refiner_for("tip", shipped_segmenter) is None
    assert proc.refiner_for("centre", shipped_segmenter) is None
    assert "off" in proc.refiner_notes["tip"] and "off" in proc.refiner_notes["centre"]
