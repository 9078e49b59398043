"""Synthetic training / validation / test slices from the simulated MRI (:mod:`tracker_core.mrsim`).

Each sample is one 2D slice as the three-slice tracker acquires it:

* ``"axial"`` — a slice (nearly) perpendicular to the needle near its entry or near its tip; the label is the
  needle's cross-section artefact;
* ``"refined"`` — an oblique slice (nearly) containing the whole needle; the label is the needle as a line.

Randomised per sample: needle pose and angle θ to B0, gauge, insertion depth, field strength, sequence
(TR, flip angle, readout bandwidth and polarity, slice thickness, pixel spacing), noise, breast texture (phantom
seed), lesion (a distractor), fiducial markers (distractors), and the slice's misalignment against the true
needle (a few mm and degrees, as the tracker makes). A fraction of slices has no needle in it (retracted).

Labels are the simulator's own ``SliceResult.artifact_mask`` (one instance per slice; empty = no needle).
Splits are seeded apart and the **test split draws from parameter ranges the training split never sees**
(other gauges, angles to B0, flip angles, TRs, noise levels, thicknesses, phantom seeds) — see
:data:`SPLITS` and docs/segmentation.md.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from tracker_core.geometry import SlicePose

from .evaluate import EvalSample, coco_ground_truth
from .model import KIND_CHANNEL, KINDS

log = logging.getLogger(__name__)

Range = tuple[float, float]

#: B0 direction in patient LPS for head-first supine (device +z = patient −z).
B0_PATIENT = np.array([0.0, 0.0, -1.0])


@dataclass(frozen=True)
class SplitRanges:
    """Parameter ranges of one split. Ranges are unions of closed intervals ``((lo, hi), ...)``."""

    gauges: tuple[int, ...]
    theta_deg: tuple[Range, ...]
    """Angle between needle axis and B0."""
    field_T: tuple[float, ...]
    TR_ms: tuple[Range, ...]
    flip_deg: tuple[Range, ...]
    bandwidth_hz_per_px: tuple[Range, ...]
    noise_sigma: tuple[Range, ...]
    thickness_mm: tuple[Range, ...]
    spacing_mm: tuple[Range, ...]
    phantom_seeds: tuple[int, int]
    """Half-open range of phantom (texture) seeds."""
    misalign_mm: float = 3.0
    misalign_deg: float = 5.0
    p_no_needle: float = 0.15
    p_refined: float = 0.45
    p_fiducials: float = 0.3
    p_target_lesion: float = 0.35
    """The lesion is the biopsy target: centred within about its own size of the needle tip, so the tip
    enters or approaches it (the slices the tracker sees at the end of every insertion)."""


_TRAIN_KW: dict[str, object] = dict(
    gauges=(12, 14, 16, 18, 20), theta_deg=((30.0, 60.0), (72.0, 90.0)), field_T=(1.5, 3.0),
    TR_ms=((2.8, 4.0), (4.8, 5.2)), flip_deg=((30.0, 50.0), (65.0, 70.0)), bandwidth_hz_per_px=((650.0, 1300.0),),
    noise_sigma=((2.0, 9.0), (13.0, 15.0)), thickness_mm=((4.0, 6.5),), spacing_mm=((1.25, 1.75),))

SPLITS: dict[str, SplitRanges] = {
    # Training brackets the held-out bands of TR, flip angle and noise from both sides (so the test measures
    # interpolation into unseen values, not only extrapolation); gauges, angle bands, bandwidths, thicknesses
    # and textures of the test split lie wholly outside the training ranges.
    "train": SplitRanges(**_TRAIN_KW, phantom_seeds=(0, 1000)),  # type: ignore[arg-type]
    "val": SplitRanges(**_TRAIN_KW, phantom_seeds=(1000, 1100)),  # type: ignore[arg-type]
    # Held out: odd gauges, the 60–72° and 20–30° bands, TR 4.0–4.8 ms, flip 50–65°, wider and narrower
    # bandwidths, noise 9–13, thinner and thicker slices, unseen textures.
    "test": SplitRanges(
        gauges=(11, 13, 15, 17, 19), theta_deg=((20.0, 30.0), (60.0, 72.0)), field_T=(1.5, 3.0),
        TR_ms=((4.0, 4.8),), flip_deg=((50.0, 65.0),), bandwidth_hz_per_px=((450.0, 650.0), (1300.0, 1500.0)),
        noise_sigma=((9.0, 13.0),), thickness_mm=((3.0, 4.0), (6.5, 8.0)), spacing_mm=((1.25, 1.75),),
        phantom_seeds=(5000, 6000)),
    # Calibration (optional, ``train-segmenter --val-split calib``): picks the epoch and the per-kind threshold and
    # minimum area without looking at test and without the in-distribution bias of "val". Each parameter is drawn
    # from the training ranges widened by bands that neither training nor test uses (gauges 10 and 21, 10–20° to
    # B0, shorter and longer TR, lower and higher flip, narrower and wider bandwidth, less and more noise, thinner
    # and thicker slices), so the choice is made on data off the training distribution; nothing overlaps test.
    "calib": SplitRanges(
        gauges=(10, 12, 16, 20, 21), theta_deg=((10.0, 20.0), (30.0, 60.0), (72.0, 90.0)), field_T=(1.5, 3.0),
        TR_ms=((2.5, 4.0), (4.8, 5.6)), flip_deg=((25.0, 50.0), (65.0, 75.0)),
        bandwidth_hz_per_px=((400.0, 450.0), (650.0, 1300.0), (1500.0, 1600.0)),
        noise_sigma=((1.0, 9.0), (13.0, 17.0)), thickness_mm=((2.5, 3.0), (4.0, 6.5), (8.0, 9.0)),
        spacing_mm=((1.25, 1.75),), phantom_seeds=(6000, 7000)),
}

#: Bumped whenever the generator's output changes, so cached sets of an older generator are not reused.
DATASET_VERSION = 2
#: Seed offset per split so no two splits share a random stream.
SPLIT_SEED: dict[str, int] = {"train": 11, "val": 22, "test": 33, "calib": 44}
SHAPE = (192, 192)
#: Slices per phantom texture (consecutive indices).
PHANTOM_BLOCK = 25


def _uniform(rng: np.random.Generator, ranges: Sequence[Range]) -> float:
    widths = np.array([hi - lo for lo, hi in ranges], dtype=float)
    k = int(rng.choice(len(ranges), p=widths / widths.sum())) if widths.sum() > 0 else 0
    lo, hi = ranges[k]
    return float(rng.uniform(lo, hi))


def _rotate(v: NDArray[np.float64], axis: NDArray[np.float64], angle_rad: float) -> NDArray[np.float64]:
    a = axis / np.linalg.norm(axis)
    out: NDArray[np.float64] = (v * math.cos(angle_rad) + np.cross(a, v) * math.sin(angle_rad)
                                + a * float(a @ v) * (1 - math.cos(angle_rad)))
    return out


def _perp(v: NDArray[np.float64], rng: np.random.Generator) -> NDArray[np.float64]:
    r = rng.standard_normal(3)
    r -= float(r @ v) * v
    out: NDArray[np.float64] = r / np.linalg.norm(r)
    return out


def _tilt(n: NDArray[np.float64], max_deg: float, rng: np.random.Generator) -> NDArray[np.float64]:
    """``n`` tilted by up to ``max_deg`` about a random perpendicular axis."""
    return _rotate(n, _perp(n, rng), math.radians(rng.uniform(0.0, max_deg)))


@dataclass
class SyntheticSlice:
    """One generated slice and its label."""

    image: NDArray[np.float32]
    """Magnitude image (rows, columns), the simulator's float32 units."""
    mask: NDArray[np.bool_]
    """The needle artefact (the simulator's ``artifact_mask``); all False when the needle is not in the slice."""
    kind: str
    meta: dict[str, object] = field(default_factory=dict)
    background: NDArray[np.float32] | None = None
    """With ``generate_slice(..., background=True)`` and a needle in the slice: the same slice rendered without
    the needle and without noise (the signal the label compares with); else None."""
    background_floor: float | None = None
    """The signal below which the label rule ignores a pixel (the simulator's floor), with ``background``."""


def _direction(rng: np.random.Generator, theta_deg: float) -> NDArray[np.float64]:
    """A unit needle direction at ``theta_deg`` to B0 that points into the breast (posterior, +y mostly)."""
    th = math.radians(theta_deg)
    phi = rng.uniform(math.radians(25.0), math.radians(155.0))  # azimuth in the x–y plane, y > 0
    sgn = 1.0 if rng.random() < 0.5 else -1.0
    return np.array([math.sin(th) * math.cos(phi), math.sin(th) * math.sin(phi), sgn * math.cos(th)])


def generate_slice(split: str, index: int, shape: tuple[int, int] = SHAPE, background: bool = False
                   ) -> SyntheticSlice:
    """Sample ``index`` of ``split``: deterministic from (split, index). ``background``: also render the slice
    without the needle and noise (:attr:`SyntheticSlice.background`, for :mod:`.label_oracle`); the sample
    itself is the same either way."""
    from tracker_core.mrsim import ARTIFACT_FLOOR_FRACTION, Lesion, MRSimulator, Needle, Phantom, SequenceParams

    r = SPLITS[split]
    rng = np.random.default_rng(np.random.SeedSequence([SPLIT_SEED[split], int(index)]))
    # Consecutive blocks of PHANTOM_BLOCK indices share a texture (building one costs ~0.3 s); the block's seed is
    # drawn from the split's own seed range.
    lo_seed, hi_seed = r.phantom_seeds
    block_rng = np.random.default_rng(np.random.SeedSequence([SPLIT_SEED[split], 0xB10C, int(index) // PHANTOM_BLOCK]))
    phantom_seed = int(block_rng.integers(lo_seed, hi_seed))
    # Lesion: a box or a sphere somewhere central in the breast (a distractor: darker or brighter tissue).
    lesion_c = np.array([rng.uniform(-35, 35), rng.uniform(-35, 15), rng.uniform(-25, 25)])
    lesion_meta: dict[str, object]
    if rng.random() < 0.5:
        size = [float(x) for x in rng.uniform([8, 6, 4], [25, 16, 10])]
        lesion = Lesion.box(center_patient=lesion_c, size_mm=tuple(size))
        lesion_meta = {"shape": "box", "center_patient": lesion_c.tolist(), "size_mm": size}
    else:
        dia = float(rng.uniform(6, 18))
        lesion = Lesion.sphere(center_patient=lesion_c, diameter_mm=dia)
        lesion_meta = {"shape": "sphere", "center_patient": lesion_c.tolist(), "diameter_mm": dia}
    phantom = Phantom.breast(seed=phantom_seed, lesion=lesion)
    target_lesion = bool(rng.random() < r.p_target_lesion)
    gauge = int(rng.choice(r.gauges))
    field_T = float(rng.choice(r.field_T))
    theta = _uniform(rng, r.theta_deg)
    # Tip somewhere in the central breast; direction at theta to B0; entry where the shaft meets the skin.
    entry, needle = None, None
    for _ in range(50):
        tip = np.array([rng.uniform(-40, 40), rng.uniform(-40, 20), rng.uniform(-30, 30)])
        d = _direction(rng, theta)
        cand = Needle(tip_patient=tip, direction_patient=d, length_mm=150.0, gauge=gauge)
        e = cand.entry_in(phantom)
        if e is not None and 15.0 <= float(np.linalg.norm(tip - e)) <= 110.0 and bool(phantom.contains(tip[None])[0]):
            entry, needle = e, cand
            break
    if needle is None or entry is None:
        raise RuntimeError(f"{split}[{index}]: no valid needle pose found in 50 tries")
    if target_lesion:
        # The lesion the needle is aimed at: centred on the needle's path within about its own size of the tip
        # (the tip short of it, inside it, or just through it), the same shape and size as drawn above.
        les_dia, les_size = lesion_meta.get("diameter_mm"), lesion_meta.get("size_mm")
        ext = float(les_dia) / 2 if isinstance(les_dia, float) else 0.5 * float(np.min(np.asarray(les_size)))
        along = float(rng.uniform(-1.0, 1.5)) * ext
        c_t = needle.tip_patient + along * needle.direction_patient + _perp(needle.direction_patient, rng) \
            * float(rng.uniform(0.0, 0.6)) * ext
        if bool(phantom.contains(c_t[None])[0]):
            lesion = Lesion.sphere(center_patient=c_t, diameter_mm=float(les_dia)) if isinstance(les_dia, float) else \
                Lesion.box(center_patient=c_t, size_mm=tuple(np.asarray(les_size, dtype=float)))
            lesion_meta = {**lesion_meta, "center_patient": c_t.tolist(), "target": True}
            phantom = Phantom.breast(seed=phantom_seed, lesion=lesion)
    direction = needle.direction_patient
    depth = float(np.linalg.norm(needle.tip_patient - entry))
    params = SequenceParams.bssfp_2d(
        TR_ms=_uniform(rng, r.TR_ms), flip_deg=_uniform(rng, r.flip_deg),
        bandwidth_hz_per_px=_uniform(rng, r.bandwidth_hz_per_px), noise_sigma=_uniform(rng, r.noise_sigma),
        readout_sign=int(rng.choice([-1, 1])))
    params = SequenceParams.bssfp_2d(**{**params.as_dict(), "TE_ms": 0.5 * params.TR_ms})
    thickness = _uniform(rng, r.thickness_mm)
    sp = _uniform(rng, r.spacing_mm)
    kind = "refined" if rng.random() < r.p_refined else "axial"
    no_needle = bool(rng.random() < r.p_no_needle)
    # Slice pose as the tracker would plan it from a slightly wrong estimate.
    if kind == "axial":
        where = "entry" if rng.random() < 0.5 else "tip"
        s = float(rng.uniform(4.0, min(20.0, 0.6 * depth))) if where == "entry" else float(rng.uniform(-1.0, 12.0))
        centre = entry + s * direction if where == "entry" else needle.tip_patient - s * direction
        normal = _tilt(direction, r.misalign_deg, rng)
        read_hint = _perp(normal, rng)
    else:
        where = "along"
        centre = entry + float(rng.uniform(0.35, 0.65)) * depth * direction
        n0 = _perp(direction, rng)
        normal = _tilt(n0, r.misalign_deg, rng)
        read_hint = direction if rng.random() < 0.5 else _perp(normal, rng)
    offset = rng.uniform(-1.0, 1.0, 3) * r.misalign_mm
    in_plane_shift = _perp(normal, rng) * rng.uniform(0.0, 12.0)
    pose = SlicePose.from_normal(centre + offset + in_plane_shift, normal, read_hint=read_hint)
    fiducials = None
    if rng.random() < r.p_fiducials:
        # Markers near the slice plane (within the slab) as on a robot's end effector: bright spheres.
        u = _perp(normal, rng)
        w = np.cross(normal, u)
        fiducials = np.array([pose.position + a * u + b * w + c * normal for a, b, c in
                              rng.uniform([-80, -80, -1.5], [80, 80, 1.5], (int(rng.integers(2, 6)), 3))])
    noise_seed = int(rng.integers(2**31))
    sim = MRSimulator(phantom, field_strength_T=field_T, seed=phantom_seed)
    res = sim.slice(pose, None if no_needle else needle, shape=shape, spacing=(sp, sp), thickness_mm=thickness,
                    params=params, fiducials_patient=fiducials, noise_seed=noise_seed)
    mask = np.asarray(res.artifact_mask, dtype=bool)
    meta: dict[str, object] = {
        "split": split, "index": int(index), "kind": kind, "where": where, "no_needle": no_needle,
        "phantom_seed": phantom_seed, "gauge": gauge, "field_T": field_T, "theta_deg": round(theta, 3),
        "depth_mm": round(depth, 3), "thickness_mm": thickness, "spacing_mm": sp,
        "sequence": params.as_dict(), "n_fiducials": 0 if fiducials is None else len(fiducials),
        "mask_px": int(mask.sum()),
        "pose": {"position": pose.position.tolist(), "normal": pose.normal.tolist(), "phase": pose.phase.tolist(),
                 "read": pose.read.tolist()},
        "needle": {"tip_patient": needle.tip_patient.tolist(), "direction_patient": direction.tolist(),
                   "entry_patient": entry.tolist()},
        "lesion": lesion_meta,
        "fiducials_patient": None if fiducials is None else fiducials.tolist(),
        "noise_seed": noise_seed,
    }
    bg = None
    if background and not no_needle:
        bg = np.asarray(sim.slice(pose, None, shape=shape, spacing=(sp, sp), thickness_mm=thickness, params=params,
                                  fiducials_patient=fiducials, noise_seed=noise_seed).noise_free, dtype=np.float32)
    floor = None if bg is None else ARTIFACT_FLOOR_FRACTION * sim.signal_scale
    return SyntheticSlice(image=np.asarray(res.image, dtype=np.float32), mask=mask, kind=kind, meta=meta,
                          background=bg, background_floor=floor)


# ------------------------------------------------------------------------------------------------- datasets
@dataclass
class SyntheticSet:
    """Many slices of one split, stacked."""

    images: NDArray[np.float32]
    masks: NDArray[np.bool_]
    kinds: list[str]
    meta: list[dict[str, object]]

    def __len__(self) -> int:
        return len(self.kinds)

    @property
    def kind_index(self) -> NDArray[np.int64]:
        return np.array([KIND_CHANNEL[k] for k in self.kinds], dtype=np.int64)

    def eval_samples(self) -> list[EvalSample]:
        """Ground truth only (no detections), e.g. for :func:`coco_ground_truth`."""
        return [EvalSample(kind=k, shape=tuple(m.shape), gt_masks=[m] if m.any() else [])  # type: ignore[arg-type]
                for k, m in zip(self.kinds, self.masks, strict=True)]

    def to_coco(self) -> dict[str, object]:
        """COCO instance-segmentation JSON (RLE) of the labels; image ``file_name`` = ``split/index``."""
        names = [f"{m['split']}/{int(m['index']):06d}" for m in self.meta]  # type: ignore[call-overload]
        d = coco_ground_truth(self.eval_samples(), names)
        images = d["images"]
        assert isinstance(images, list)
        for img, m in zip(images, self.meta, strict=True):
            img["meta"] = m
        return d

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(p, images=self.images, masks=np.packbits(self.masks, axis=-1),
                            mask_shape=np.array(self.masks.shape), kinds=np.array(self.kinds),
                            meta=np.array(json.dumps(self.meta)))
        return p

    @classmethod
    def load(cls, path: str | Path) -> SyntheticSet:
        with np.load(Path(path), allow_pickle=False) as z:
            shape = tuple(int(s) for s in z["mask_shape"])
            masks = np.unpackbits(z["masks"], axis=-1, count=shape[-1]).astype(bool).reshape(shape)
            return cls(images=z["images"].astype(np.float32), masks=masks, kinds=[str(k) for k in z["kinds"]],
                       meta=json.loads(str(z["meta"])))


def _gen_one(args: tuple[str, int]) -> SyntheticSlice:
    return generate_slice(*args)


def generate_set(split: str, n: int, start: int = 0, workers: int = 1, progress: bool = True) -> SyntheticSet:
    """Slices ``start .. start + n − 1`` of ``split`` (deterministic), with a progress bar."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {sorted(SPLITS)}, got {split!r}")
    jobs = [(split, i) for i in range(start, start + n)]
    out: list[SyntheticSlice] = []
    bar = tqdm(total=n, desc=f"generate {split}", unit="slice", disable=not progress)
    if workers > 1:
        import multiprocessing as mp

        with mp.get_context("fork").Pool(workers) as pool:
            for s in pool.imap(_gen_one, jobs, chunksize=4):
                out.append(s)
                bar.update()
    else:
        for j in jobs:
            out.append(_gen_one(j))
            bar.update()
    bar.close()
    if not out:
        return SyntheticSet(np.zeros((0, *SHAPE), np.float32), np.zeros((0, *SHAPE), bool), [], [])
    return SyntheticSet(images=np.stack([s.image for s in out]), masks=np.stack([s.mask for s in out]),
                        kinds=[s.kind for s in out], meta=[s.meta for s in out])


def cached_set(split: str, n: int, cache_dir: str | Path, workers: int = 1, progress: bool = True) -> SyntheticSet:
    """:func:`generate_set` cached as ``cache_dir/{split}_{n}_v{DATASET_VERSION}.npz`` (regenerated if missing)."""
    p = Path(cache_dir) / f"{split}_{n}_v{DATASET_VERSION}.npz"
    if p.is_file():
        log.info("using cached %s", p)
        return SyntheticSet.load(p)
    ds = generate_set(split, n, workers=workers, progress=progress)
    ds.save(p)
    return ds


def split_ranges_dict() -> dict[str, dict[str, object]]:
    """The split definitions as plain data (for the model card)."""
    return {k: asdict(v) for k, v in SPLITS.items()}


__all__ = ["KINDS", "SPLITS", "SplitRanges", "SyntheticSet", "SyntheticSlice", "cached_set", "generate_set",
           "generate_slice", "split_ranges_dict"]
