"""The tip-accuracy bench replaces a lesion whose plan is refused by the next draw for the same depth.

A refused plan is produced here by a stand-in for one draw's procedure (a real one needs a whole simulated
biopsy per draw); what is tested is the bench's own bookkeeping around it: which draw is scored, what the row
says about the refused ones, and that a trial whose every draw is refused is an error, not a silent gap.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

from console.bench import tip_accuracy


def _refusing(refuse: set[int], calls: list[int]) -> Callable[..., dict[str, Any]]:
    def fake(seed: int, draw: int, depth_mm: float, updates: int, segmenter: str | None,
             axis_in_plane_fusion: bool, tip_refiner: str | None = None,
             centre_refiner: str | None = None) -> dict[str, Any]:
        calls.append(draw)
        if draw in refuse:
            raise tip_accuracy._PlanRefusedError(f"trial seed={seed}, draw {draw}: target not reachable")
        return {"seed": seed, "draw": draw, "depth_mm": depth_mm}
    return fake


def test_a_refused_draw_is_replaced_and_listed_in_the_row(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    monkeypatch.setattr(tip_accuracy, "_one_draw", _refusing({0, 1}, calls))
    row = tip_accuracy.one_trial(1003, 30.0, 3, None)
    assert calls == [0, 1, 2]
    assert row["draw"] == 2
    assert len(row["refused_draws"]) == 2
    assert "draw 0" in row["refused_draws"][0] and "draw 1" in row["refused_draws"][1]


def test_an_accepted_first_draw_is_the_only_one(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    monkeypatch.setattr(tip_accuracy, "_one_draw", _refusing(set(), calls))
    row = tip_accuracy.one_trial(1000, 18.43, 3, None)
    assert calls == [0] and row["draw"] == 0 and row["refused_draws"] == []


def test_every_draw_refused_is_an_error_naming_the_trial(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    monkeypatch.setattr(tip_accuracy, "_one_draw", _refusing(set(range(tip_accuracy.MAX_DRAWS)), calls))
    with pytest.raises(RuntimeError, match=r"seed=1004: 5 lesions drawn, every plan refused"):
        tip_accuracy.one_trial(1004, 40.0, 3, None)
    assert calls == list(range(tip_accuracy.MAX_DRAWS))
