"""``needle-console train-segmenter``: regenerate the synthetic data, train, evaluate, ship weights + model card.

Data is cached under ``--cache-dir`` (gitignored ``out/``) as ``{split}_{n}_v{DATASET_VERSION}.npz``; delete it
to regenerate.
The weights go to ``--out/needle_unet.pt`` with ``MODEL_CARD.md`` and ``model_card.json`` beside them.
``--smoke`` is a tiny end-to-end run (seconds to a minute) that writes to ``out/segmentation/smoke`` unless
``--out`` is given, never over the shipped weights.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import time
from pathlib import Path

import numpy as np
import torch

from tracker_core.segmentation import (
    ClassicalSegmenter,
    EvalSample,
    NeedleSegmenter,
    NeedleUNet,
    coco_map,
    count_parameters,
    evaluate_segmenter,
    instances_from_probability,
    load_needle_segmenter,
    load_weights,
    normalize_image,
    save_weights,
)
from tracker_core.segmentation.dataset import SPLITS, SyntheticSet, cached_set, split_ranges_dict
from tracker_core.segmentation.grow import add_level
from tracker_core.segmentation.train import SegmentationArrays, TrainConfig, train

log = logging.getLogger(__name__)
REPO = Path(__file__).resolve().parents[2]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--n-train", type=int, default=2400, help="training slices")
    p.add_argument("--n-val", type=int, default=300, help="validation slices (picks the best epoch)")
    p.add_argument("--val-split", choices=("val", "calib"), default="val",
                   help="the split that picks the epoch and calibrates the thresholds: 'val' (the training ranges, "
                        "other textures) or 'calib' (the training ranges widened by bands neither training nor "
                        "test uses)")
    p.add_argument("--n-test", type=int, default=600, help="held-out test slices (other parameter ranges)")
    p.add_argument("--epochs", type=int, default=None,
                   help="epochs to run (default 20; with --minutes, as many as the budget allows)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=4e-3)
    p.add_argument("--crop", type=int, default=128, help="training crop side in px (0: whole slices)")
    p.add_argument("--channels", default="8,16,32,48", help="U-Net channels per level, comma-separated")
    p.add_argument("--minutes", type=float, default=None, help="stop after the epoch that passes this budget")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--workers", type=int, default=2, help="processes generating data")
    p.add_argument("--cache-dir", default=str(REPO / "out" / "segmentation"), help="where the .npz data goes")
    p.add_argument("--out", default=None, help="output folder (default static/models; smoke: out/segmentation/smoke)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pos-weight", type=float, default=1.0, help="BCE weight of needle pixels")
    p.add_argument("--dice", choices=("pooled", "per-image"), default="pooled",
                   help="soft Dice pooled per kind over the batch, or per slice and averaged")
    p.add_argument("--region-loss", choices=("dice", "lovasz"), default="dice",
                   help="the term beside the BCE: soft Dice (see --dice) or the Lovász hinge per slice (an IoU "
                        "surrogate)")
    p.add_argument("--ema", type=float, default=None, metavar="DECAY",
                   help="also validate an exponential moving average of the weights (decay per step, e.g. 0.999) "
                        "each epoch and keep it when it scores best")
    p.add_argument("--init", default=None, help="continue training from this weight file (same architecture)")
    p.add_argument("--add-level", type=int, default=None, metavar="CHANNELS",
                   help="with --init: grow the network by one level of CHANNELS at the bottom before training, "
                        "initialised to compute what the --init network computes (tracker_core.segmentation.grow)")
    p.add_argument("--recalibrate", default=None, metavar="WEIGHTS",
                   help="no training: re-calibrate this weight file's per-kind thresholds / minimum areas on the "
                        "validation split, re-evaluate, and rewrite weights + model card (training record kept)")
    p.add_argument("--smoke", action="store_true", help="a tiny run: 24/8/8 slices, 1 epoch, a 2-level net")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _arrays(ds: SyntheticSet) -> SegmentationArrays:
    return SegmentationArrays(images=np.stack([normalize_image(im) for im in ds.images]) if len(ds) else
                              np.zeros((0, 1, 1), np.float32), masks=ds.masks, kinds=ds.kind_index)


def _val_score(ds: SyntheticSet):  # type: ignore[no-untyped-def]
    def score(model: NeedleUNet) -> float:
        rep = evaluate_segmenter(NeedleSegmenter(model), list(ds.images), ds.kinds, list(ds.masks))
        vals = [rep.coco[k]["map50_95"] for k in rep.coco]
        log.info("val %s", rep.summary())
        return float(np.mean(vals)) if vals else 0.0
    return score


#: Training slices whose bottom-level statistics initialise a level added with ``--add-level``.
GROW_SAMPLE = 64

THRESHOLD_GRID = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
MIN_AREA_GRID = (3, 6, 10, 15, 20, 30)


def calibrate_thresholds(seg: NeedleSegmenter, ds: SyntheticSet
                         ) -> tuple[dict[str, float], dict[str, int], dict[str, object]]:
    """Per-kind probability threshold and smallest instance area maximising COCO mAP50 + mAP50-95 on the
    validation split."""
    probs = [seg.probability(im, k) for im, k in zip(ds.images, ds.kinds, strict=True)]
    best: dict[str, float] = {}
    best_area: dict[str, int] = {}
    table: dict[str, object] = {}
    for kind in ("axial", "refined"):
        idx = [i for i, k in enumerate(ds.kinds) if k == kind]
        if not idx or not any(ds.masks[i].any() for i in idx):
            continue
        rows = []
        for thr in THRESHOLD_GRID:
            for area in MIN_AREA_GRID:
                samples = []
                for i in idx:
                    dets = instances_from_probability(probs[i], kind, thr, area, seg.group_px,
                                                      score_ring_px=seg.score_ring_px)
                    gt = ds.masks[i]
                    samples.append(EvalSample(kind, tuple(gt.shape), [gt] if gt.any() else [],  # type: ignore
                                              [d.mask for d in dets], [d.score for d in dets]))
                r = coco_map(samples)[kind]
                rows.append({"threshold": thr, "min_area_px": area, "map50": round(r["map50"], 4),
                             "map50_95": round(r["map50_95"], 4)})
        pick = max(rows, key=lambda row: (row["map50"] + row["map50_95"], -abs(float(row["threshold"]) - 0.5),
                                          -float(row["min_area_px"])))
        best[kind] = float(pick["threshold"])
        best_area[kind] = int(pick["min_area_px"])
        table[kind] = rows
    return best, best_area, table


def _loss_name(cfg: TrainConfig) -> str:
    if cfg.region_loss == "lovasz":
        return "BCE + Lovász hinge (per slice, averaged)"
    return ("BCE + soft Dice (per slice, averaged)" if cfg.dice_per_image
            else "BCE + soft Dice (per kind, pooled over the batch)")


def _score_rule(card: dict[str, object]) -> str:
    """How the card's detections were scored (cards from before the expected-IoU score say nothing: mean)."""
    ring = int(card.get("score_ring_px", 0))  # type: ignore[call-overload]
    return (f"score = the mask's expected IoU under the map (ring {ring} px)" if ring > 0
            else "score = mean probability")


def _training_line(tr: object) -> str:
    """One line per training stage, oldest first (``previous_training`` chains earlier stages)."""
    stages = []
    while isinstance(tr, dict):
        cfg = tr.get("config") or {}
        assert isinstance(cfg, dict)
        grown = tr.get("added_level")
        stages.append(f"{f'grown by a level of {grown} channels, ' if grown else ''}"
                      f"{tr.get('epochs_run')} epochs in {tr.get('seconds')} s "
                      f"(best epoch {tr.get('best_epoch')}; "
                      f"lr {cfg.get('lr')}, crop {cfg.get('crop')}, batch {cfg.get('batch_size')}, "
                      f"BCE pos_weight {cfg.get('pos_weight', 1.0)}"
                      f"{', Dice per slice' if cfg.get('dice_per_image') else ''}"
                      f"{', Lovász hinge' if cfg.get('region_loss') == 'lovasz' else ''}"
                      f"{', the moving average of the weights kept' if tr.get('best_is_ema') else ''})")
        tr = tr.get("previous_training")
    if not stages:
        return "not recorded"
    return "; then ".join(reversed(stages)) + f". {TRAINING_NOTE}"


TRAINING_NOTE = ("Loss BCE + soft Dice per kind; AdamW with warm-up + cosine decay; flips, transposes, "
                 "needle-biased random crops and gamma as augmentation. Full history in model_card.json.")


def _epoch_split(card: dict[str, object]) -> str:
    """The split that picked the last training stage's epoch (``val`` before the option existed)."""
    tr = card.get("training")
    return str(tr.get("validation_split", "val")) if isinstance(tr, dict) else "val"


def _card_md(card: dict[str, object]) -> str:
    s = card["scores"]
    assert isinstance(s, dict)
    t = s["test"]
    assert isinstance(t, dict)
    lines = [
        "# Model card: needle_unet.pt", "",
        "Needle susceptibility-artefact segmenter for the three-slice tracker (tracker_core.segmentation).",
        "Loaded with `torch.load(weights_only=True)` by `tracker_core.segmentation.load_segmenter()`.", "",
        "## Model", "",
        f"- Architecture: full-resolution U-Net, channels per level {card['channels']}, two 1×1 heads "
        "(axial, refined), BatchNorm folded into the convs at load time; instances = connected components of "
        f"p > {card['threshold']} (lobes within {card['group_px']} px grouped), {_score_rule(card)}.",
        f"- Parameters: {card['n_parameters']:,}; file size {card['file_bytes']:,} bytes.",
        f"- Training: {_training_line(card.get('training'))}", "",
        "## Data (all synthetic, from tracker_core.mrsim; no real scans)", "",
        f"- Slices: {card['data']}",
        f"- Best epoch chosen on the `{_epoch_split(card)}` split, the per-kind threshold and minimum area on the "
        f"`{card.get('validation_split', 'val')}` split (`train-segmenter --val-split`; model_card.json → "
        "threshold_calibration_val).",
        "- Labels: the simulator's artefact mask (one instance per slice; needle-free slices have none).",
        "- The test split draws gauges, angles to B0, TR, flip angle, bandwidths, noise, thickness and phantom "
        "textures from ranges training never sees (see model_card.json → splits and docs/segmentation.md).", "",
        "## Scores (held-out test split)", "",
        "COCO = pycocotools mask AP at native resolution; YOLO = our re-implementation of the Ultralytics AP "
        "integration (trapezoid over 101 interpolated recall points; a perfect model scores 0.995).", "",
        "| model | axial mAP50 | axial mAP50-95 | refined mAP50 | refined mAP50-95 | median ms/slice |",
        "|---|---|---|---|---|---|",
    ]
    for name in ("unet", "classical"):
        r = t[name]
        assert isinstance(r, dict)
        for flavour, pre in (("COCO", ""), ("YOLO", "yolo_")):
            lines.append(f"| {name} ({flavour}) | {r.get(pre + 'axial_map50', '–')} | "
                         f"{r.get(pre + 'axial_map50_95', '–')} | {r.get(pre + 'refined_map50', '–')} | "
                         f"{r.get(pre + 'refined_map50_95', '–')} | {r.get('inference_ms_median', '–')} |")
    lines += ["", "Paper (YOLOv8-seg, real scans, `yolo val`): axial 0.822 / 0.346, refined 0.968 / 0.558.", "",
              f"Timing: {card['timing']}", "",
              "## Limits", "",
              "- Trained and tested on simulated bSSFP slices only; performance on real scanner images is not "
              "validated.",
              "- One needle per slice in training; several needles in one slice are untested.",
              "- Project targets (COCO mAP50 ≥ 0.95 axial / ≥ 0.98 refined, mAP50-95 ≥ 0.60 / ≥ 0.75) are not "
              "reached by this model; see the scores above.",
              "- Some needle-free slices still get a small false detection at the default threshold "
              "(`bench segmentation` → needle_free_fp_rate); the tracker's ROI filter is meant to remove them.",
              ""]
    return "\n".join(lines)


def epoch_count(args: argparse.Namespace) -> int:
    """``--epochs`` if given; else 20, or with ``--minutes`` no epoch limit: the time budget alone governs the run
    (the learning-rate schedule follows the budget, so a cap below it would stop before the rate has annealed)."""
    if args.epochs is not None:
        return int(args.epochs)
    return 20 if args.minutes is None else 1_000_000


def main(args: argparse.Namespace) -> int:
    if args.add_level is not None and not args.init:
        raise SystemExit("train-segmenter: --add-level grows a trained network: give it one with --init")
    torch.set_num_threads(args.threads)
    progress = not args.no_progress
    if args.smoke:
        n_train, n_val, n_test, epochs = 24, 8, 8, 1
        channels: tuple[int, ...] = (4, 8)
        out = Path(args.out) if args.out else REPO / "out" / "segmentation" / "smoke"
        cache = Path(args.cache_dir) / "smoke"
    else:
        n_train, n_val, n_test = args.n_train, args.n_val, args.n_test
        epochs = epoch_count(args)
        channels = tuple(int(c) for c in str(args.channels).split(","))
        out = Path(args.out) if args.out else REPO / "static" / "models"
        cache = Path(args.cache_dir)
    t0 = time.perf_counter()
    train_ds = cached_set("train", n_train, cache, workers=args.workers, progress=progress)
    val_ds = cached_set(args.val_split, n_val, cache, workers=args.workers, progress=progress)
    test_ds = cached_set("test", n_test, cache, workers=args.workers, progress=progress)
    t_data = time.perf_counter() - t0
    if args.recalibrate:
        net, _ = load_weights(args.recalibrate)
        old = Path(args.recalibrate).parent / "model_card.json"
        training = json.loads(old.read_text()).get("training") if old.is_file() else None
        return _finish(args, net, training, net.config.channels, out, cache, train_ds, val_ds, test_ds, t_data,
                       best_epoch=(training or {}).get("best_epoch", -1))
    init_state = None
    if args.init:
        init_net, _ = load_weights(args.init)
        if args.add_level is not None:
            sample = torch.from_numpy(_arrays(train_ds).images[:GROW_SAMPLE])[:, None]
            init_net = add_level(init_net, args.add_level, sample)
        init_state, channels = init_net.state_dict(), init_net.config.channels
    cfg = TrainConfig(epochs=epochs, batch_size=args.batch_size, lr=args.lr, crop=args.crop or None,
                      seed=args.seed, threads=args.threads, channels=channels, max_minutes=args.minutes,
                      init_state=init_state, pos_weight=args.pos_weight,
                      dice_per_image=args.dice == "per-image", region_loss=args.region_loss,
                      ema_decay=args.ema)
    previous = None
    if args.init and (Path(args.init).parent / "model_card.json").is_file():
        previous = json.loads((Path(args.init).parent / "model_card.json").read_text()).get("training")
    result = train(_arrays(train_ds), cfg, val_fn=_val_score(val_ds), progress=progress)
    training = {"epochs_run": len(result.history), "best_epoch": result.best_epoch,
                "seconds": round(result.seconds, 1),
                "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(cfg).items()
                           if k != "init_state"},
                "initialised_from": args.init, "added_level": args.add_level, "previous_training": previous,
                "validation_split": args.val_split,
                "history": result.history, "loss": _loss_name(cfg), "best_is_ema": result.best_is_ema,
                "optimizer": "AdamW, warm-up + cosine LR (over the time budget if one is set)",
                "augmentation": "flips, transposes, crops, gamma"}
    return _finish(args, result.model, training, channels, out, cache, train_ds, val_ds, test_ds, t_data,
                   best_epoch=result.best_epoch)


def _finish(args: argparse.Namespace, model: NeedleUNet, training: dict[str, object] | None,
            channels: tuple[int, ...], out: Path, cache: Path, train_ds: SyntheticSet, val_ds: SyntheticSet,
            test_ds: SyntheticSet, t_data: float, best_epoch: object) -> int:
    """Calibrate on the validation split (``--val-split``), write the weights, evaluate it and test (model and
    baseline), write the card; the card's ``scores["val"]`` are on that split."""
    n_train, n_val, n_test = len(train_ds), len(val_ds), len(test_ds)
    kind_thresholds, kind_areas, calibration = calibrate_thresholds(NeedleSegmenter(model), val_ds)
    weights = save_weights(out / "needle_unet.pt", model, kind_thresholds=kind_thresholds,
                           kind_min_area_px=kind_areas, meta={
        "trained_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "best_epoch": best_epoch,
        "n_train": n_train, "smoke": bool(args.smoke), "initialised_from": args.init,
        "recalibrated_from": args.recalibrate})
    seg = load_needle_segmenter(weights, num_threads=args.threads)
    scores: dict[str, dict[str, dict[str, float]]] = {}
    for split, ds in (("val", val_ds), ("test", test_ds)):
        scores[split] = {
            "unet": evaluate_segmenter(seg, list(ds.images), ds.kinds, list(ds.masks)).summary(),
            "classical": evaluate_segmenter(ClassicalSegmenter(), list(ds.images), ds.kinds,
                                            list(ds.masks)).summary(),
        }
    for split, ds in (("train", train_ds), (args.val_split, val_ds), ("test", test_ds)):
        (cache / f"{split}_{len(ds)}_coco.json").write_text(json.dumps(ds.to_coco()))
    card: dict[str, object] = {
        "file": weights.name, "file_bytes": weights.stat().st_size, "channels": list(channels),
        "n_parameters": count_parameters(model), "threshold": seg.kind_thresholds or seg.threshold,
        "min_area_px": seg.kind_min_area_px or seg.min_area_px,
        "threshold_calibration_val": calibration, "validation_split": args.val_split, "group_px": seg.group_px,
        "score_ring_px": seg.score_ring_px,
        "data": {"train": n_train, args.val_split: n_val, "test": n_test, "generation_s": round(t_data, 1),
                 "kinds_train": {k: train_ds.kinds.count(k) for k in ("axial", "refined")},
                 "needle_free_train": int(sum(1 for m in train_ds.masks if not m.any()))},
        "splits": split_ranges_dict(),
        "training": training,
        "scores": scores,
        "timing": {"inference_ms_median_test": scores["test"]["unet"].get("inference_ms_median"),
                   "threads": args.threads, "machine": f"{platform.processor() or platform.machine()}, "
                   f"{torch.get_num_threads()} torch threads, shared with other jobs",
                   "note": "per slice: normalisation + network + connected components"},
        "splits_seeded_apart": sorted(SPLITS),
    }
    (out / "model_card.json").write_text(json.dumps(card, indent=2) + "\n")
    (out / "MODEL_CARD.md").write_text(_card_md(card))
    print(json.dumps(scores["test"], indent=2))
    print(f"weights: {weights} ({weights.stat().st_size} bytes); model card: {out / 'MODEL_CARD.md'}")
    return 0
