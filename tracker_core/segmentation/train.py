"""Training loop for :class:`~tracker_core.segmentation.model.NeedleUNet`: BCE + Dice (or the Lovász hinge), AdamW,
warm-up + cosine LR, optionally an exponential moving average of the weights.

Each sample trains only the head of its own kind (``"axial"`` → channel 0, ``"refined"`` → channel 1); a
needle-free slice teaches its head to say "nothing here". Augmentation: random flips and transposes (the
artefact's orientation depends on the readout direction, which the scanner may swap), random crops (cheaper
steps on 2 cores), and a random intensity gamma (the normalisation makes gain and offset irrelevant already).
The epoch with the best validation score (mean of the two kinds' COCO mask mAP50-95) is kept.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import cast

import numpy as np
import torch
from numpy.typing import NDArray
from torch.nn import functional
from tqdm import tqdm

from .model import KIND_CHANNEL, KINDS, NeedleUNet, UNetConfig

log = logging.getLogger(__name__)


@dataclass
class SegmentationArrays:
    """A set of slices ready for training: normalised images, label masks and each slice's kind."""

    images: NDArray[np.float32]
    """``(N, H, W)`` float32, already through :func:`~tracker_core.segmentation.normalize.normalize_image`."""
    masks: NDArray[np.bool_]
    """``(N, H, W)`` bool: the needle artefact (all False for needle-free slices)."""
    kinds: NDArray[np.int64]
    """``(N,)`` head index per slice (``KIND_CHANNEL``)."""

    def __post_init__(self) -> None:
        if self.images.ndim != 3 or self.masks.shape != self.images.shape or self.kinds.shape != (len(self.images),):
            raise ValueError(f"inconsistent arrays: images {self.images.shape}, masks {self.masks.shape}, "
                             f"kinds {self.kinds.shape}")
        if len(self.kinds) and not set(np.unique(self.kinds).tolist()) <= set(KIND_CHANNEL.values()):
            raise ValueError(f"kinds must be in {sorted(KIND_CHANNEL.values())}, got {np.unique(self.kinds)}")

    def __len__(self) -> int:
        return int(self.images.shape[0])


@dataclass
class TrainConfig:
    """Training hyper-parameters."""

    epochs: int = 20
    batch_size: int = 16
    lr: float = 4e-3
    weight_decay: float = 1e-4
    crop: int | None = 128
    """Side of the random training crop (pixels, a multiple of the model's), None for whole slices."""
    dice_weight: float = 1.0
    dice_per_image: bool = False
    """Soft Dice per slice, averaged (a 5 px cross-section counts as much as a 150 px needle, and any pixel
    predicted in a needle-free slice costs), instead of pooled per kind over the batch."""
    pos_weight: float = 1.0
    """BCE weight of needle pixels (> 1 against the under-confidence tiny cross-sections cause)."""
    region_loss: str = "dice"
    """The term beside the BCE: ``"dice"`` (soft Dice, see ``dice_per_image``) or ``"lovasz"`` (the Lovász hinge
    per slice: a convex surrogate of 1 − IoU, the quantity mask mAP50-95 grades)."""
    ema_decay: float | None = None
    """Also keep an exponential moving average of the weights (and BatchNorm statistics) with this decay per step;
    each epoch both the trained and the averaged model are validated, and the best of either is kept."""
    seed: int = 0
    threads: int = 2
    channels: tuple[int, ...] = (8, 16, 32, 48)
    init_state: dict[str, torch.Tensor] | None = None
    """Start from these weights (a state dict of the same architecture) instead of a fresh init."""
    max_minutes: float | None = None
    """Wall-clock budget: the LR schedule anneals over it and training stops when it is spent."""


@dataclass
class TrainResult:
    model: NeedleUNet
    history: list[dict[str, float]] = field(default_factory=list)
    best_epoch: int = -1
    seconds: float = 0.0
    best_is_ema: bool = False
    """Whether the kept weights are the moving average's (``TrainConfig.ema_decay``) rather than the trained ones."""


def _augment(x: NDArray[np.float32], y: NDArray[np.bool_], rng: np.random.Generator, crop: int | None
             ) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    if crop is not None and (x.shape[0] > crop or x.shape[1] > crop):
        # Bias crops toward the needle so most steps see it.
        if y.any() and rng.random() < 0.8:
            vv, uu = np.nonzero(y)
            k = int(rng.integers(len(vv)))
            cv, cu = int(vv[k]), int(uu[k])
            v0 = int(np.clip(cv - rng.integers(crop // 8, crop - crop // 8), 0, x.shape[0] - crop))
            u0 = int(np.clip(cu - rng.integers(crop // 8, crop - crop // 8), 0, x.shape[1] - crop))
        else:
            v0 = int(rng.integers(0, x.shape[0] - crop + 1))
            u0 = int(rng.integers(0, x.shape[1] - crop + 1))
        x, y = x[v0:v0 + crop, u0:u0 + crop], y[v0:v0 + crop, u0:u0 + crop]
    if rng.random() < 0.5:
        x, y = x[:, ::-1], y[:, ::-1]
    if rng.random() < 0.5:
        x, y = x[::-1], y[::-1]
    if rng.random() < 0.5:
        x, y = x.T, y.T
    if rng.random() < 0.5:
        g = float(np.exp(rng.normal(0.0, 0.25)))
        x = (np.sign(x) * np.abs(x) ** g).astype(np.float32)
    return np.ascontiguousarray(x, dtype=np.float32), np.ascontiguousarray(y)


def lovasz_hinge(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The Lovász hinge per image, averaged (Berman, Triki & Blaschko, CVPR 2018): the Lovász extension of the
    Jaccard loss 1 − IoU(target, prediction) evaluated on the hinge errors ``max(0, 1 − s·logit)`` (s = ±1 for
    needle / background). ``logits`` and ``target`` are ``(N, H, W)``; a needle-free image costs its largest error.
    """
    if logits.shape != target.shape or logits.dim() != 3:
        raise ValueError(f"lovasz_hinge: logits {tuple(logits.shape)} and target {tuple(target.shape)} must both be "
                         "(N, H, W)")
    losses = []
    for lg, gt in zip(logits.flatten(1), target.flatten(1), strict=True):
        errors = 1.0 - lg * (2.0 * gt - 1.0)
        errors_sorted, perm = torch.sort(errors, descending=True)
        gt_sorted = gt[perm]
        total = gt_sorted.sum()
        intersection = total - gt_sorted.cumsum(0)
        union = total + (1.0 - gt_sorted).cumsum(0)
        jaccard = 1.0 - intersection / union
        grad = torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]])
        losses.append(torch.dot(functional.relu(errors_sorted), grad))
    return torch.stack(losses).mean()


def loss_fn(logits: torch.Tensor, target: torch.Tensor, kinds: torch.Tensor, dice_weight: float = 1.0,
            pos_weight: float = 1.0, per_image: bool = False, region: str = "dice") -> torch.Tensor:
    """BCE over the sample's own head plus a soft Dice per kind over the batch (pooled, so empty slices count),
    or with ``per_image`` a soft Dice per slice, averaged over the batch (small masks weigh as much as large);
    with ``region="lovasz"`` the Lovász hinge per slice instead of the Dice (weighted by ``dice_weight``)."""
    if region not in ("dice", "lovasz"):
        raise ValueError(f"region loss must be 'dice' or 'lovasz', got {region!r}")
    sel = logits.gather(1, kinds.view(-1, 1, 1, 1).expand(-1, 1, *logits.shape[2:]))[:, 0]
    bce = functional.binary_cross_entropy_with_logits(sel, target, pos_weight=torch.tensor(float(pos_weight)))
    if region == "lovasz":
        return bce + dice_weight * lovasz_hinge(sel, target)
    p = torch.sigmoid(sel)
    if per_image:
        inter = (p * target).sum(dim=(1, 2))
        per = 1.0 - (2.0 * inter + 1.0) / (p.sum(dim=(1, 2)) + target.sum(dim=(1, 2)) + 1.0)
        return bce + dice_weight * per.mean()
    dice_terms = []
    for k in range(len(KINDS)):
        m = kinds == k
        if bool(m.any()):
            pk, tk = p[m], target[m]
            inter = (pk * tk).sum()
            dice_terms.append(1.0 - (2.0 * inter + 1.0) / (pk.sum() + tk.sum() + 1.0))
    dice = torch.stack(dice_terms).mean() if dice_terms else torch.zeros((), dtype=p.dtype)
    return bce + dice_weight * dice


def learning_rate(lr: float, step: int, total_steps: int, elapsed_s: float, budget_s: float | None,
                  warm_up: bool = True) -> float:
    """Warm-up over the first 5 % of the run, then cosine decay to 2 % of ``lr``. With a time budget the run's
    progress is the larger of the steps done and the budget spent, for the warm-up as for the decay: the rate has
    annealed when the budget is spent however loaded the machine is, and warms up however large the epoch cap."""
    progress = step / total_steps if budget_s is None else max(step / total_steps, elapsed_s / budget_s)
    progress = min(1.0, progress)
    warm = min(1.0, max((step + 1) / max(1, int(0.05 * total_steps)), progress / 0.05)) if warm_up else 1.0
    return lr * warm * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * progress)))


def train(train_set: SegmentationArrays, cfg: TrainConfig, val_fn: Callable[[NeedleUNet], float] | None = None,
          progress: bool = True) -> TrainResult:
    """Train a fresh :class:`NeedleUNet` on ``train_set``; ``val_fn(model) -> score`` picks the best epoch."""
    if len(train_set) == 0:
        raise ValueError("training set is empty")
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    model = NeedleUNet(UNetConfig(channels=tuple(cfg.channels)))
    if cfg.init_state is not None:
        model.load_state_dict(cfg.init_state)
    if cfg.crop is not None and cfg.crop % model.config.multiple:
        raise ValueError(f"crop {cfg.crop} must be a multiple of {model.config.multiple}")
    model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    ema = None
    if cfg.ema_decay is not None:
        if not 0.0 < cfg.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in (0, 1), got {cfg.ema_decay}")
        ema = torch.optim.swa_utils.AveragedModel(
            model, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(cfg.ema_decay), use_buffers=True)
    steps_per_epoch = max(1, math.ceil(len(train_set) / cfg.batch_size))
    total_steps = cfg.epochs * steps_per_epoch
    budget_s = None if cfg.max_minutes is None else 60.0 * cfg.max_minutes

    def lr_at(step: int, elapsed_s: float) -> float:
        return learning_rate(cfg.lr, step, total_steps, elapsed_s, budget_s, warm_up=cfg.init_state is None)

    step = 0
    out_of_time = False
    result = TrainResult(model=model)
    best_score, best_state = -math.inf, copy.deepcopy(model.state_dict())
    t0 = time.perf_counter()
    for epoch in range(cfg.epochs):
        model.train()
        order = rng.permutation(len(train_set))
        losses: list[float] = []
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{cfg.epochs}" if budget_s is None
                   else f"epoch {epoch + 1} ({cfg.max_minutes:g} min budget)", disable=not progress,
                   unit="batch", leave=False)
        for b in bar:
            idx = order[b * cfg.batch_size:(b + 1) * cfg.batch_size]
            pairs = [_augment(train_set.images[i], train_set.masks[i], rng, cfg.crop) for i in idx]
            x = torch.from_numpy(np.stack([p[0] for p in pairs]))[:, None].contiguous(
                memory_format=torch.channels_last)
            y = torch.from_numpy(np.stack([p[1] for p in pairs]).astype(np.float32))
            k = torch.from_numpy(train_set.kinds[idx].astype(np.int64))
            for g in opt.param_groups:
                g["lr"] = lr_at(step, time.perf_counter() - t0)
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(model(x), y, k, cfg.dice_weight, cfg.pos_weight, cfg.dice_per_image, cfg.region_loss)
            loss.backward()
            opt.step()
            if ema is not None:
                ema.update_parameters(model)
            step += 1
            losses.append(float(loss.detach()))
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}", lr=f"{opt.param_groups[0]['lr']:.1e}")
            if budget_s is not None and time.perf_counter() - t0 > budget_s:
                out_of_time = True
                break
        bar.close()
        rec: dict[str, float] = {"epoch": float(epoch + 1), "train_loss": float(np.mean(losses)),
                                 "elapsed_s": time.perf_counter() - t0}
        if val_fn is not None:
            model.eval()
            score = float(val_fn(copy.deepcopy(model)))
            rec["val_score"] = score
            if score > best_score:
                best_score, best_state, result.best_epoch = score, copy.deepcopy(model.state_dict()), epoch + 1
                result.best_is_ema = False
            if ema is not None:
                # The validator gets its own copy (as the trained model's); the state kept is the average's.
                ema_score = float(val_fn(cast(NeedleUNet, copy.deepcopy(ema.module)).eval()))
                rec["val_score_ema"] = ema_score
                if ema_score > best_score:
                    best_score, best_state, result.best_epoch = ema_score, copy.deepcopy(ema.module.state_dict()), \
                        epoch + 1
                    result.best_is_ema = True
        elif ema is not None:
            best_state, result.best_epoch = copy.deepcopy(ema.module.state_dict()), epoch + 1
            result.best_is_ema = True
        else:
            best_state, result.best_epoch = copy.deepcopy(model.state_dict()), epoch + 1
        result.history.append(rec)
        msg = " ".join(f"{k}={v:.4f}" for k, v in rec.items())
        log.info("%s", msg)
        if progress:
            tqdm.write(msg)
        if out_of_time:
            log.info("time budget of %.1f min spent in epoch %d", cfg.max_minutes, epoch + 1)
            break
    model.load_state_dict(best_state)
    result.model = model.eval().to(memory_format=torch.contiguous_format)
    result.seconds = time.perf_counter() - t0
    return result
