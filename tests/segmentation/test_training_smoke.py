"""A tiny run of the real training loop and of ``needle-console train-segmenter --smoke`` (seconds)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from console.cli import main as cli_main
from tracker_core.segmentation import load_needle_segmenter, normalize_image
from tracker_core.segmentation.dataset import generate_set
from tracker_core.segmentation.segmenter import SCORE_RING_PX
from tracker_core.segmentation.train import SegmentationArrays, TrainConfig, loss_fn, train


def test_training_loop_lowers_the_loss_on_simulated_slices() -> None:
    ds = generate_set("train", 6, progress=False)
    arrays = SegmentationArrays(images=np.stack([normalize_image(i) for i in ds.images]), masks=ds.masks,
                                kinds=ds.kind_index)
    cfg = TrainConfig(epochs=6, batch_size=3, lr=1e-2, crop=64, channels=(4, 8), threads=1, seed=0)
    res = train(arrays, cfg, progress=False)
    losses = [h["train_loss"] for h in res.history]
    assert len(losses) == 6 and all(np.isfinite(losses))
    assert losses[-1] < losses[0]
    assert res.best_epoch == 6  # without a validation function the last epoch is kept


def test_loss_is_low_for_the_right_head_only() -> None:
    import torch

    target = torch.zeros(2, 16, 16)
    target[:, 4:8, 4:8] = 1.0
    good = torch.full((2, 2, 16, 16), -8.0)
    good[:, 0, 4:8, 4:8] = 8.0  # head 0 right, head 1 says nothing
    kinds_axial = torch.tensor([0, 0])
    kinds_refined = torch.tensor([1, 1])
    assert float(loss_fn(good, target, kinds_axial)) < 0.01
    assert float(loss_fn(good, target, kinds_refined)) > 0.9


def test_train_segmenter_smoke_writes_loadable_weights_and_a_model_card(tmp_path: Path) -> None:
    out = tmp_path / "models"
    rc = cli_main(["train-segmenter", "--smoke", "--out", str(out), "--cache-dir", str(tmp_path / "cache"),
                   "--workers", "1", "--threads", "1", "--no-progress"])
    assert rc == 0
    seg = load_needle_segmenter(out / "needle_unet.pt", num_threads=None)
    assert seg.config.channels == (4, 8) and seg.meta["smoke"] is True
    card = json.loads((out / "model_card.json").read_text())
    assert set(card["scores"]["test"]) == {"unet", "classical"}
    assert "axial_map50" in card["scores"]["test"]["unet"] or "refined_map50" in card["scores"]["test"]["unet"]
    assert "Model card" in (out / "MODEL_CARD.md").read_text()
    # The card says how its detections were scored: by their expected IoU, the segmenter's rule.
    assert card["score_ring_px"] == SCORE_RING_PX > 0
    assert f"expected IoU under the map (ring {SCORE_RING_PX} px)" in (out / "MODEL_CARD.md").read_text()
    coco = json.loads((tmp_path / "cache" / "smoke" / "test_8_coco.json").read_text())
    assert len(coco["images"]) == 8 and {c["name"] for c in coco["categories"]} == {"axial", "refined"}


def test_train_segmenter_can_calibrate_on_the_calibration_split(tmp_path: Path) -> None:
    """``--val-split calib`` generates and uses that split for the thresholds, and the card says so."""
    out = tmp_path / "models"
    rc = cli_main(["train-segmenter", "--smoke", "--val-split", "calib", "--out", str(out), "--cache-dir",
                   str(tmp_path / "cache"), "--workers", "1", "--threads", "1", "--no-progress"])
    assert rc == 0
    card = json.loads((out / "model_card.json").read_text())
    assert card["validation_split"] == "calib" and card["data"]["calib"] == 8 and "val" not in card["data"]
    calib = json.loads((tmp_path / "cache" / "smoke" / "calib_8_coco.json").read_text())
    assert {im["meta"]["split"] for im in calib["images"]} == {"calib"}
    assert not (tmp_path / "cache" / "smoke" / "val_8_coco.json").exists()
    assert card["training"]["validation_split"] == "calib"
    assert "epoch chosen on the `calib` split, the per-kind threshold and minimum area on the `calib` split" in (
        out / "MODEL_CARD.md").read_text()
    # Re-calibrated on "val": the thresholds' split changes, the epoch's (the training record's) does not.
    rc = cli_main(["train-segmenter", "--smoke", "--recalibrate", str(out / "needle_unet.pt"), "--out",
                   str(tmp_path / "recal"), "--cache-dir", str(tmp_path / "cache"), "--workers", "1", "--threads", "1",
                   "--no-progress"])
    assert rc == 0
    assert "epoch chosen on the `calib` split, the per-kind threshold and minimum area on the `val` split" in (
        tmp_path / "recal" / "MODEL_CARD.md").read_text()


@pytest.mark.parametrize("bad", [["--crop", "30"]])
def test_bad_training_options_are_refused(tmp_path: Path, bad: list[str]) -> None:
    ds = generate_set("train", 2, progress=False)
    arrays = SegmentationArrays(images=np.stack([normalize_image(i) for i in ds.images]), masks=ds.masks,
                                kinds=ds.kind_index)
    with pytest.raises(ValueError, match="multiple"):
        train(arrays, TrainConfig(epochs=1, crop=int(bad[1]), channels=(4, 8, 8)), progress=False)


def test_per_image_dice_weighs_a_missed_small_mask_like_a_large_one() -> None:
    """Pooled over the batch, a missed 4 px cross-section hides behind a 100 px needle found right; per slice it
    costs as much as the large one would."""
    import torch

    target = torch.zeros(2, 16, 16)
    target[0, 2:12, 2:12] = 1.0  # 100 px, predicted right
    target[1, 6:8, 6:8] = 1.0  # 4 px, missed
    logits = torch.full((2, 2, 16, 16), -8.0)
    logits[0, 0, 2:12, 2:12] = 8.0
    kinds = torch.tensor([0, 0])
    pooled = float(loss_fn(logits, target, kinds))
    per_image = float(loss_fn(logits, target, kinds, per_image=True))
    assert pooled < 0.1 and per_image > pooled + 0.3
    # Both are ~0 when every mask is right, and per slice an empty slice with a false detection costs too.
    logits[1, 0, 6:8, 6:8] = 8.0
    assert float(loss_fn(logits, target, kinds, per_image=True)) < 0.01
    empty = torch.zeros(1, 16, 16)
    fp = torch.full((1, 2, 16, 16), -8.0)
    fp[0, 0, 0:3, 0:3] = 8.0
    assert float(loss_fn(fp, empty, torch.tensor([0]), per_image=True)) > 0.8


def test_a_time_budget_alone_sets_no_epoch_limit() -> None:
    """With ``--minutes`` and no ``--epochs`` the budget governs (a 20-epoch cap would stop a 60-minute run after
    20 minutes with the learning rate still high); ``--epochs`` still wins when given."""
    import argparse

    from console.commands.train_segmenter import add_arguments, epoch_count

    p = argparse.ArgumentParser()
    add_arguments(p)
    assert epoch_count(p.parse_args([])) == 20
    assert epoch_count(p.parse_args(["--minutes", "60"])) >= 10_000
    assert epoch_count(p.parse_args(["--minutes", "60", "--epochs", "7"])) == 7


def test_the_learning_rate_warms_up_and_anneals_over_a_time_budget_whatever_the_epoch_cap() -> None:
    """With a budget and no epoch limit (``epoch_count``: a million epochs) the warm-up still ends at 5 % of the
    budget and the rate reaches 2 % at its end; without a budget the schedule is the step-count one."""
    import math

    from tracker_core.segmentation.train import learning_rate

    def cosine(frac: float) -> float:
        return 0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * frac))

    huge, budget = 1_000_000 * 450, 3600.0
    assert learning_rate(1e-3, 0, huge, 0.0, budget) < 1e-6  # warming up
    assert learning_rate(1e-3, 5000, huge, 0.05 * budget, budget) == pytest.approx(1e-3 * cosine(0.05))
    assert learning_rate(1e-3, 20000, huge, 0.5 * budget, budget) == pytest.approx(1e-3 * 0.51)
    assert learning_rate(1e-3, 40000, huge, budget, budget) == pytest.approx(1e-3 * 0.02)
    assert learning_rate(1e-3, 0, huge, 0.0, budget, warm_up=False) == pytest.approx(1e-3)
    # no budget: 1000 steps, warm-up over the first 50
    assert learning_rate(1e-3, 9, 1000, 123.0, None) == pytest.approx(1e-3 * (10 / 50) * cosine(0.009))
    assert learning_rate(1e-3, 500, 1000, 0.0, None) == pytest.approx(1e-3 * 0.51)


def test_the_lovasz_hinge_at_a_set_of_unit_errors_is_that_sets_jaccard_loss() -> None:
    """At hinge errors that are 1 on a set M of pixels and 0 elsewhere (logit 0 there, ±1 with the right sign
    elsewhere) the Lovász extension equals the Jaccard loss of M itself, |M| / |G ∪ M| (Berman et al., eq. 8),
    whatever M and G; with every pixel right by a margin it is 0, and it grows with the errors."""
    import torch

    from tracker_core.segmentation.train import lovasz_hinge

    rng = np.random.default_rng(3)
    for _ in range(20):
        gt = rng.random((2, 6, 7)) < rng.uniform(0.0, 0.5)
        wrong = rng.random((2, 6, 7)) < rng.uniform(0.05, 0.5)
        logits = np.where(gt, 1.0, -1.0)
        logits[wrong] = 0.0
        got = float(lovasz_hinge(torch.tensor(logits), torch.tensor(gt, dtype=torch.float64)))
        want = np.mean([wrong[i].sum() / (gt[i] | wrong[i]).sum() for i in range(2)])
        assert got == pytest.approx(want, abs=1e-9)
    gt_t = torch.tensor(gt, dtype=torch.float64)
    right = torch.tensor(np.where(gt, 3.0, -3.0))
    assert float(lovasz_hinge(right, gt_t)) == 0.0
    assert float(lovasz_hinge(0.1 * right, gt_t)) > float(lovasz_hinge(0.3 * right, gt_t)) > 0.0  # margins < 1
    with pytest.raises(ValueError, match="must both be"):
        lovasz_hinge(right[0], gt_t[0])
    # In the training loss it replaces the Dice; an unknown name is refused.
    kinds = torch.tensor([0, 1])
    both = torch.stack([right, right], 1)
    assert float(loss_fn(both, gt_t, kinds, region="lovasz")) < 0.1
    with pytest.raises(ValueError, match="region loss"):
        loss_fn(both, gt_t, kinds, region="iou")


def test_a_moving_average_of_the_weights_is_validated_and_kept_when_it_scores_best() -> None:
    """With ``ema_decay`` each epoch validates the trained and then the averaged model; here the validator prefers
    every second model it sees (the averaged one), so that one is kept: different weights from the trained ones."""
    import torch

    ds = generate_set("train", 8, progress=False)
    arrays = SegmentationArrays(images=np.stack([normalize_image(i) for i in ds.images]), masks=ds.masks,
                                kinds=ds.kind_index)
    seen: list[dict[str, torch.Tensor]] = []

    def val_fn(model: torch.nn.Module) -> float:
        seen.append({k: v.clone() for k, v in model.state_dict().items()})
        return float(len(seen) % 2 == 0) + 0.01 * len(seen)

    from tracker_core.segmentation.model import NeedleUNet, UNetConfig

    start = {k: v.clone() for k, v in NeedleUNet(UNetConfig(channels=(4, 8))).state_dict().items()}
    cfg = TrainConfig(epochs=2, batch_size=4, crop=32, channels=(4, 8), ema_decay=0.5, lr=1e-2, init_state=start)
    result = train(arrays, cfg, val_fn=val_fn, progress=False)
    assert len(seen) == 4 and [set(r) >= {"val_score", "val_score_ema"} for r in result.history] == [True, True]
    assert result.best_is_ema and result.best_epoch == 2
    kept = result.model.state_dict()
    assert all(torch.equal(kept[k], seen[3][k]) for k in kept)
    weights = [k for k in kept if kept[k].is_floating_point()]
    assert not all(torch.equal(seen[2][k], seen[3][k]) for k in weights)
    # An average of the recent weights (decay 0.5 per step): it has left the start and lies nearer the trained
    # weights than the start does.
    def dist(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
        return float(sum(((a[k].float() - b[k].float()) ** 2).sum() for k in weights)) ** 0.5

    assert dist(seen[3], start) > 0.1 * dist(seen[2], start)
    assert dist(seen[3], seen[2]) < dist(start, seen[2])
    with pytest.raises(ValueError, match="ema_decay"):
        train(arrays, TrainConfig(epochs=1, crop=32, channels=(4, 8), ema_decay=1.0), progress=False)


def test_the_model_cards_training_line_names_the_lovasz_loss_and_a_kept_average() -> None:
    from console.commands.train_segmenter import _training_line

    first = {"epochs_run": 5, "seconds": 10.0, "best_epoch": 4, "config": {"lr": 0.004, "crop": 128, "batch_size": 16}}
    second = {"epochs_run": 36, "seconds": 3600.0, "best_epoch": 32, "best_is_ema": True, "previous_training": first,
              "config": {"lr": 0.001, "crop": 96, "batch_size": 16, "pos_weight": 3.0, "region_loss": "lovasz"}}
    line = _training_line(second)
    older, newer = line.split("; then ")
    assert "Lovász" not in older and "moving average" not in older
    assert "36 epochs" in newer and "Lovász hinge" in newer and "the moving average of the weights kept" in newer
