"""Train the learned refiners on simulated slices: the tip refiner (:mod:`tracker_core.segmentation.tip_refiner`)
and the cross-section centre refiner (:mod:`tracker_core.segmentation.centre_refiner`).

Every sample is made as the tracker makes its measurement. A random 14G needle in an mrsim breast phantom (60 % from
the robot's side, roughly along patient ±x, 40 % from random anterior directions; 12–75 mm in tissue, 1.5 T,
default bSSFP), and an estimate of it that is a little off:

* **tip**: the refined plane the planner chooses for the estimate (entry ~0.6 mm, direction ~1.2°, depth ~2 mm
  off, as the tracker's own estimates are), the segmenter's ``refined`` detections gated by the ROI, and
  ``locate_needle`` on the gated mask; the target is the simulator's physical tip along the located axis from the
  artifact's tip end (mm);
* **centre**: the two cross-sections the planner chooses for the estimate (entry ~1 mm, direction ~1.5° off: the
  kinematic prior's errors after skipped steps), the segmenter's ``axial`` detections gated by the ROI, and the
  gated mask's centroid; the target is where the true needle crosses the slab's mid-plane, from the centroid,
  along (e1, e2) (mm).

Phantom seeds split training from held-out data (training 20000–20023, held out 30000–30007; none is a seed the
benches or the segmenter's data use). ``needle-console train-refiners [--kind tip|centre|both]`` (or ``python -m
tracker_core.tracking.refiner_training``) generates, trains, evaluates against the method each replaces (the
offset table; the centroid) on the held-out samples, and writes ``tip_refiner.pt`` / ``centre_refiner.pt`` with a
card each into ``--out`` (default static/models).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from tracker_core.localization import LocalizationError, NeedlePrior, locate_needle, mask_points_patient

from .roi_gate import gate_cross_section, gate_refined
from .slice_planner import NeedleLine, PlannerConfig, PlanningError, SlicePlanner

TRAIN_PHANTOMS = tuple(range(20000, 20024))
TEST_PHANTOMS = tuple(range(30000, 30008))
B0_PATIENT = np.array([0.0, 0.0, -1.0])
Kind = Literal["tip", "centre"]


@dataclass
class RefinerSamples:
    """Patches ``(N, 2, …)``, scalars ``(N, k)``, targets ``(N,)`` (tip) or ``(N, 2)`` (centre) in mm, the
    replaced method's error on the same samples (table tip along the axis; centroid along e1, e2), and per
    sample (angle to B0 °, depth mm, phantom seed)."""

    patches: NDArray[np.float32]
    scalars: NDArray[np.float32]
    targets: NDArray[np.float32]
    baseline_errors: NDArray[np.float32]
    info: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.targets)

    @classmethod
    def concat(cls, parts: Sequence[RefinerSamples]) -> RefinerSamples:
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                     ("patches", "scalars", "targets", "baseline_errors", "info")))


_Drawn = tuple[Any, Any, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], float, int]


def _random_needle(rng: np.random.Generator, phantoms: dict[int, Any], phantom_seeds: Sequence[int]) -> _Drawn | None:
    """(phantom, mrsim needle, tip, direction, entry, depth, phantom seed), or None for a draw to discard."""
    from tracker_core.mrsim import Needle, Phantom

    ps = int(phantom_seeds[int(rng.integers(0, len(phantom_seeds)))])
    if ps not in phantoms:
        phantoms[ps] = Phantom.breast(seed=ps)
    ph = phantoms[ps]
    target = np.array([10.0, -15.0, 5.0]) + rng.uniform([-25, -15, -20], [25, 15, 20])
    if not bool(ph.contains(target[None, :])[0]):
        return None
    if rng.random() < 0.6:  # from the robot's side, roughly along ±x
        d = np.array([1.0, -0.2, 0.1]) + rng.normal(0.0, 0.35, 3)
        d[0] = abs(d[0]) * (1.0 if rng.random() < 0.5 else -1.0)
    else:
        d = rng.normal(size=3) + np.array([0.0, 2.0, 0.0])
    d /= float(np.linalg.norm(d))
    needle = Needle(target, d, length_mm=150.0, gauge=14)
    entry = needle.entry_in(ph)
    if entry is None:
        return None
    depth = float(np.linalg.norm(target - entry))
    if not 12.0 <= depth <= 75.0:
        return None
    return ph, needle, target, d, np.asarray(entry, dtype=np.float64), depth, ps


def _estimate_of(rng: np.random.Generator, entry: NDArray[np.float64], d: NDArray[np.float64], depth: float,
                 entry_sigma_mm: float, direction_sigma_deg: float, depth_sigma_mm: float) -> NeedleLine:
    ax = np.cross(d, rng.normal(size=3))
    ax /= float(np.linalg.norm(ax))
    ang = np.radians(abs(rng.normal(0.0, direction_sigma_deg)))
    d_est = d * np.cos(ang) + np.cross(ax, d) * np.sin(ang)
    return NeedleLine(entry + rng.normal(0.0, entry_sigma_mm, 3), d_est / float(np.linalg.norm(d_est)),
                      depth + float(rng.normal(0.0, depth_sigma_mm)))


def generate_samples(kind: Kind, n: int, seed: int, phantom_seeds: Sequence[int], segmenter: Any = None,
                     progress: Callable[[int], None] | None = None) -> RefinerSamples:
    """``n`` samples of ``kind`` (see the module doc); ``segmenter`` defaults to the shipped one."""
    from tracker_core.mrsim import MRSimulator
    from tracker_core.segmentation import load_segmenter, normalize_image
    from tracker_core.segmentation.centre_refiner import centre_frame, centre_patch, centre_scalars
    from tracker_core.segmentation.tip_refiner import tip_patch, tip_scalars

    seg: Any = segmenter if segmenter is not None else load_segmenter(num_threads=1)
    planner = SlicePlanner(PlannerConfig())
    thick = planner.config.thickness_mm
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x719 if kind == "tip" else 0xC37]))
    phantoms: dict[int, Any] = {}
    P: list[NDArray[np.float32]] = []
    Z: list[NDArray[np.float32]] = []
    Y: list[Any] = []
    B: list[Any] = []
    M: list[tuple[float, float, float]] = []
    while len(Y) < n:
        drawn = _random_needle(rng, phantoms, phantom_seeds)
        if drawn is None:
            continue
        ph, needle, target, d, entry, depth, ps = drawn
        sim = MRSimulator(ph, seed=int(rng.integers(1 << 30)))
        if kind == "tip":
            line = _estimate_of(rng, entry, d, depth, 0.6, 1.2, 2.0)
            try:
                pose = planner.plan_refined(line)
            except PlanningError:
                continue
            res = sim.slice(pose, needle, shape=(192, 192), spacing=(1.5, 1.5), thickness_mm=thick)
            T = res.T_patient_pixel
            dets, prob = seg.segment_with_probability(res.image, "refined")
            det = gate_refined(dets, T, line, 15.0, 0.5)
            if det is None:
                continue
            try:
                est = locate_needle(det.mask, T, prior=NeedlePrior(line.entry_patient, line.direction_patient,
                                                                   line.depth_mm, 2.0),
                                    score=float(det.score), b0_patient=B0_PATIENT)
            except LocalizationError:
                continue
            a = np.asarray(est.axis_patient)
            art = np.asarray(est.artifact_tip_patient)
            P.append(tip_patch(normalize_image(res.image), prob, T, art, a))
            Z.append(tip_scalars(a, T, B0_PATIENT))
            Y.append(float((target - art) @ a))
            B.append(float((np.asarray(est.tip_patient) - target) @ a))
            M.append((float(est.angle_to_b0_deg), depth, float(ps)))
        else:
            line = _estimate_of(rng, entry, d, depth, 1.0, 1.5, 2.0)
            try:
                plan = planner.plan_cross_sections(line)
            except PlanningError:
                continue
            for pose in (plan.entry, plan.tip):
                res = sim.slice(pose, needle, shape=(192, 192), spacing=(1.5, 1.5), thickness_mm=thick)
                T = res.T_patient_pixel
                dets, prob = seg.segment_with_probability(res.image, "axial")
                hit = gate_cross_section(dets, T, line, 15.0)
                if hit is None:
                    continue
                det, _ = hit
                c = mask_points_patient(det.mask, T).mean(axis=0)
                e1, e2, nrm = centre_frame(T, B0_PATIENT)
                s = float((c - target) @ nrm) / float(d @ nrm)  # the true line's crossing of the mid-plane
                cross = target + s * d
                if not 0.0 < float((cross - entry) @ d) < depth:
                    continue
                v = cross - c
                P.append(centre_patch(normalize_image(res.image), prob, T, c, e1, e2))
                Z.append(centre_scalars(T, line.direction_patient, B0_PATIENT, e1, e2))
                Y.append([float(v @ e1), float(v @ e2)])
                B.append([-float(v @ e1), -float(v @ e2)])
                M.append((float(np.degrees(np.arccos(min(1.0, abs(float(d @ B0_PATIENT)))))), depth, float(ps)))
                if len(Y) >= n:
                    break
        if progress is not None:
            progress(len(Y))
    return RefinerSamples(np.array(P, dtype=np.float32), np.array(Z, dtype=np.float32), np.array(Y, dtype=np.float32),
                          np.array(B, dtype=np.float32), np.array(M, dtype=np.float64))


def _generate_part(args: tuple[Kind, int, int, tuple[int, ...]]) -> RefinerSamples:
    kind, n, seed, phantoms = args
    import torch

    torch.set_num_threads(1)
    return generate_samples(kind, n, seed, phantoms)


def generate_parallel(kind: Kind, n: int, seed: int, phantom_seeds: Sequence[int], workers: int = 2
                      ) -> RefinerSamples:
    """:func:`generate_samples` split over ``workers`` processes (seeds ``seed·100 + k``)."""
    workers = max(1, int(workers))
    sizes = [n // workers + (k < n % workers) for k in range(workers)]
    jobs = [(kind, s, seed * 100 + k, tuple(phantom_seeds)) for k, s in enumerate(sizes) if s > 0]
    if len(jobs) == 1:
        return _generate_part(jobs[0])
    with ProcessPoolExecutor(max_workers=len(jobs)) as pool:
        return RefinerSamples.concat(list(pool.map(_generate_part, jobs)))


def _new_net(kind: Kind) -> Any:
    from tracker_core.segmentation.centre_refiner import CentreRefinerNet
    from tracker_core.segmentation.tip_refiner import TipRefinerNet

    return TipRefinerNet() if kind == "tip" else CentreRefinerNet()


def train_net(kind: Kind, data: RefinerSamples, epochs: int = 60, lr: float = 3e-3, batch_size: int = 64,
              seed: int = 0, progress: Callable[[int, float], None] | None = None
              ) -> tuple[Any, float, list[dict[str, float]]]:
    """A trained network of ``kind`` (Huber loss, AdamW, one-cycle LR; the tip refiner's patches flipped across
    the needle at random, the artifact being as likely mirrored), its training seconds and history."""
    import torch
    from torch import nn

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = _new_net(kind)
    X, Zs, Y = (torch.from_numpy(np.ascontiguousarray(v)) for v in (data.patches, data.scalars, data.targets))
    steps = max(1, (len(Y) + batch_size - 1) // batch_size)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=epochs * steps)
    history: list[dict[str, float]] = []
    t0 = time.perf_counter()
    for ep in range(epochs):
        net.train()
        order = rng.permutation(len(Y))
        losses = []
        for b in range(steps):
            j = torch.from_numpy(order[b * batch_size:(b + 1) * batch_size])
            if len(j) == 0:
                continue
            x = X[j].clone()
            if kind == "tip":
                flip = torch.rand(len(j)) < 0.5
                x[flip] = x[flip].flip(-1)
            loss = nn.functional.huber_loss(net(x, Zs[j]), Y[j], delta=1.0)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
        history.append({"epoch": float(ep + 1), "loss": float(np.mean(losses)), "elapsed_s": time.perf_counter() - t0})
        if progress is not None:
            progress(ep + 1, float(np.mean(losses)))
    return net.eval(), time.perf_counter() - t0, history


def predict(net: Any, data: RefinerSamples) -> NDArray[np.float64]:
    import torch

    with torch.no_grad():
        out = net(torch.from_numpy(data.patches), torch.from_numpy(data.scalars)).numpy()
    return np.asarray(out, dtype=np.float64)


def error_stats(err: NDArray[np.floating]) -> dict[str, float]:
    """Of signed errors (tip, along the needle) or error vectors (centre: their lengths; ``mean``/``sd`` per
    component are then left out): n, mean, sd, mean abs, median abs, p90 abs (mm)."""
    e = np.asarray(err, dtype=np.float64)
    out: dict[str, float] = {"n": float(len(e))}
    if e.ndim == 1:
        out.update(mean=float(e.mean()), sd=float(e.std()))
        mag = np.abs(e)
    else:
        out.update(rms=float(np.sqrt((e ** 2).sum(axis=1).mean())))
        mag = np.linalg.norm(e, axis=1)
    out.update(mae=float(mag.mean()), median_abs=float(np.median(mag)), p90_abs=float(np.percentile(mag, 90)))
    return out


def card_text(kind: Kind, stats: dict[str, Any]) -> str:
    """The model card (Markdown) of a refiner from its training statistics."""
    r, t = stats["test_refiner"], stats["test_baseline"]
    if kind == "tip":
        lo, hi = stats["offset_range_mm"]
        head = ("# Model card: tip_refiner.pt\n\n"
                "Where along the needle the physical tip lies, read from the refined slice around the artifact's tip\n"
                "end (tracker_core.segmentation.tip_refiner; used by the tracker after `locate_needle`, in place of\n"
                "the offset table's tip offset, when the segmenter is the one it was trained for).\n\n"
                f"- Input: a {stats['patch_shape'][1]}×{stats['patch_shape'][2]} patch (18 mm before to 12 mm beyond "
                "the artifact's tip end, ±4.5 mm across, 0.75 mm apart)\n"
                "  of the normalised image and the segmenter's refined probability; cos θ to B0 and the readout "
                "relation.\n"
                f"- Output: the offset along the axis (mm), clipped to [{lo:.2f}, {hi:.2f}] (the training targets' "
                "0.5–99.5 %).\n")
        base, what = "offset table (as before)", "along-needle tip error (mm, estimate − physical tip)"
        cols = "| correction | mean | sd | mean abs | median abs | p90 abs |\n|---|---|---|---|---|---|\n"
        rows = "\n".join(f"| {name} | {e['mean']:+.2f} | {e['sd']:.2f} | {e['mae']:.2f} | {e['median_abs']:.2f} | "
                         f"{e['p90_abs']:.2f} |" for name, e in ((base, t), ("tip refiner", r)))
    else:
        head = ("# Model card: centre_refiner.pt\n\n"
                "Where the needle crosses a cross-section, read from the slice around the axial mask's centroid\n"
                "(tracker_core.segmentation.centre_refiner; used by the tracker for both cross-section centres, in\n"
                "place of the centroids, when the segmenter is the one it was trained for).\n\n"
                f"- Input: a {stats['patch_shape'][1]}×{stats['patch_shape'][2]} patch (±6 mm at 0.75 mm along B0's "
                "projection e1 and n × e1) of the normalised image and\n"
                "  the segmenter's axial probability; cos θ to B0 and the readout direction in (e1, e2).\n"
                f"- Output: the crossing's offset from the centroid (mm), at most {stats['max_offset_mm']:.1f} mm "
                "long.\n")
        base, what = "centroid (as before)", "cross-section centre error (mm, distance from the needle's crossing)"
        cols = "| centre | rms | mean | median | p90 |\n|---|---|---|---|---|\n"
        rows = "\n".join(f"| {name} | {e['rms']:.2f} | {e['mae']:.2f} | {e['median_abs']:.2f} | {e['p90_abs']:.2f} |"
                         for name, e in ((base, t), ("centre refiner", r)))
    return (head +
            f"- Network: {stats['parameters']:,} parameters; {stats['epochs']} epochs in {stats['train_s']:.0f} s.\n"
            f"- Segmenter: `needle_unet.pt`, SHA-256 `{stats['segmenter_sha256'][:16]}…` (the console uses the "
            "refiner with no other).\n"
            f"- Data: {stats['n_train']} training samples from mrsim phantoms {TRAIN_PHANTOMS[0]}–{TRAIN_PHANTOMS[-1]},"
            f" {stats['n_test']} held out from phantoms {TEST_PHANTOMS[0]}–{TEST_PHANTOMS[-1]}\n"
            f"  (14G, 1.5 T, default bSSFP; generated in {stats['generation_s']:.0f} s). Simulated slices only; "
            "nothing is validated on real scanner images.\n\n"
            f"## Held-out {what}\n\n{cols}{rows}\n\n"
            f"Inference: {stats['inference_ms_median']:.2f} ms median per call (normalisation, patch sampling and "
            f"network, 1 thread, {stats['machine']}).\n")


def _time_calls(call: Callable[[], object], n: int = 60) -> float:
    times = []
    for _ in range(n):
        s = time.perf_counter()
        call()
        times.append(1000 * (time.perf_counter() - s))
    return float(np.median(times[10:]))


def train_one(kind: Kind, args: argparse.Namespace, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Generate, train, evaluate and write one refiner (``kind``) into ``args.out``; returns its statistics."""
    import torch

    from tracker_core.segmentation import DEFAULT_WEIGHTS
    from tracker_core.segmentation.centre_refiner import PATCH_MM, CentreRefiner, save_centre_refiner
    from tracker_core.segmentation.tip_refiner import PATCH_ACROSS_MM, PATCH_ALONG_MM, TipRefiner, save_tip_refiner
    from tracker_core.segmentation.weight_files import file_sha256

    torch.set_num_threads(int(args.threads))
    out = Path(args.out)
    t0 = time.perf_counter()
    log(f"{kind}: generating {args.n_train} training + {args.n_test} held-out samples ({args.workers} processes)")
    train = generate_parallel(kind, args.n_train, args.seed, TRAIN_PHANTOMS, args.workers)
    test = generate_parallel(kind, args.n_test, args.seed + 1, TEST_PHANTOMS, args.workers)
    gen_s = time.perf_counter() - t0
    log(f"{kind}: generated in {gen_s:.0f} s; training {args.epochs} epochs")
    net, train_s, history = train_net(kind, train, epochs=args.epochs, lr=args.lr, seed=args.seed,
                                      progress=lambda ep, loss: log(f"{kind}: epoch {ep}/{args.epochs} loss {loss:.4f}")
                                      if ep % 10 == 0 or ep == args.epochs else None)
    sha = file_sha256(DEFAULT_WEIGHTS)
    pred = predict(net, test)
    rng = np.random.default_rng(0)
    img = rng.normal(1.0, 0.1, (192, 192)).astype(np.float32)
    prob = rng.random((192, 192)).astype(np.float32)
    T = np.diag([1.5, 1.5, 1.0, 1.0])
    torch.set_num_threads(1)
    stats: dict[str, Any] = {"kind": kind, "n_train": len(train), "n_test": len(test), "generation_s": gen_s,
                             "epochs": args.epochs, "train_s": train_s,
                             "parameters": int(sum(p.numel() for p in net.parameters())), "segmenter_sha256": sha}
    if kind == "tip":
        lo, hi = (float(v) for v in np.percentile(train.targets, [0.5, 99.5]))
        pred = np.clip(pred, lo, hi)
        tip = TipRefiner(net, (lo, hi), sha)
        ms = _time_calls(lambda: tip.offset_mm(img, prob, T, [96.0, 96.0, 0.0], [1.0, 0.0, 0.0], B0_PATIENT))
        stats.update(patch_shape=[2, len(PATCH_ALONG_MM), len(PATCH_ACROSS_MM)], offset_range_mm=[lo, hi],
                     test_refiner=error_stats(pred - test.targets))
    else:
        m = float(np.percentile(np.linalg.norm(train.targets, axis=1), 99.5))
        norms = np.linalg.norm(pred, axis=1, keepdims=True)
        pred = pred * np.minimum(1.0, m / np.maximum(norms, 1e-12))
        centre = CentreRefiner(net, m, sha)
        ms = _time_calls(lambda: centre.centre_patient(img, prob, T, [96.0, 96.0, 0.0],
                                                       [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]))
        stats.update(patch_shape=[2, len(PATCH_MM), len(PATCH_MM)], max_offset_mm=m,
                     test_refiner=error_stats(pred - test.targets))
    torch.set_num_threads(int(args.threads))
    stats.update(test_baseline=error_stats(test.baseline_errors), inference_ms_median=ms,
                 machine=f"{platform.machine()}, {platform.processor() or 'cpu'}", history=history,
                 train_phantoms=[TRAIN_PHANTOMS[0], TRAIN_PHANTOMS[-1]],
                 test_phantoms=[TEST_PHANTOMS[0], TEST_PHANTOMS[-1]],
                 date_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    meta = json.loads(json.dumps({k: v for k, v in stats.items() if k != "history"}))
    name = "tip_refiner" if kind == "tip" else "centre_refiner"
    if kind == "tip":
        save_tip_refiner(out / f"{name}.pt", net, (stats["offset_range_mm"][0], stats["offset_range_mm"][1]), sha,
                         meta=meta)
    else:
        save_centre_refiner(out / f"{name}.pt", net, stats["max_offset_mm"], sha, meta=meta)
    card = "TIP_REFINER_CARD.md" if kind == "tip" else "CENTRE_REFINER_CARD.md"
    (out / card).write_text(card_text(kind, stats))
    (out / f"{name}_card.json").write_text(json.dumps(stats, indent=1))
    log(f"{kind}: held out: as before {stats['test_baseline']}, refiner {stats['test_refiner']}; "
        f"wrote {out / (name + '.pt')}")
    return stats


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--kind", choices=("tip", "centre", "both"), default="both", help="which refiner(s) to train")
    p.add_argument("--n-train", type=int, default=6000, help="training samples (per refiner)")
    p.add_argument("--n-test", type=int, default=600, help="held-out samples (other phantoms)")
    p.add_argument("--epochs", type=int, default=60)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--threads", type=int, default=2, help="torch threads for training")
    p.add_argument("--workers", type=int, default=2, help="processes generating data")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(Path(__file__).resolve().parents[2] / "static" / "models"),
                   help="output folder (default static/models)")


def run(args: argparse.Namespace, log: Callable[[str], None] = print) -> dict[str, Any]:
    kinds: list[Kind] = ["tip", "centre"] if args.kind == "both" else [args.kind]
    return {k: train_one(k, args, log) for k in kinds}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tracker_core.tracking.refiner_training", description=__doc__)
    add_arguments(p)
    run(p.parse_args(argv), log=lambda m: print(m, flush=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
