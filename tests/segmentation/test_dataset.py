"""The generator: labels are the simulator's ground truth, splits are disjoint where they should be."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pycocotools.coco import COCO

from tracker_core.geometry import SlicePose
from tracker_core.mrsim import Lesion, MRSimulator, Needle, Phantom, SequenceParams
from tracker_core.segmentation.dataset import SPLITS, SyntheticSet, SyntheticSlice, generate_slice

# Indices of the train split whose kind / needle presence the generator's own random stream fixes.
NEEDLE_FREE, REFINED, AXIAL = 0, 1, 4
#: A refined slice whose lesion is the biopsy target, placed at the tip.
TARGET = 6


@pytest.fixture(scope="module")
def slices() -> dict[int, SyntheticSlice]:
    return {i: generate_slice("train", i) for i in (NEEDLE_FREE, REFINED, AXIAL, TARGET)}


def _pose(s: SyntheticSlice) -> SlicePose:
    p = s.meta["pose"]
    assert isinstance(p, dict)
    return SlicePose.from_vectors(p["position"], p["normal"], p["phase"], p["read"])


def _T_pixel_patient(s: SyntheticSlice) -> np.ndarray:
    sp = float(s.meta["spacing_mm"])  # type: ignore[arg-type]
    return np.linalg.inv(_pose(s).T_patient_pixel(s.image.shape, (sp, sp)))  # type: ignore[arg-type]


def _to_pixel(s: SyntheticSlice, p_patient: np.ndarray) -> np.ndarray:
    T = _T_pixel_patient(s)
    out: np.ndarray = T[:3, :3] @ p_patient + T[:3, 3]
    return out


def test_kinds_and_needle_presence(slices: dict[int, SyntheticSlice]) -> None:
    assert slices[NEEDLE_FREE].meta["no_needle"] is True and not slices[NEEDLE_FREE].mask.any()
    assert slices[REFINED].kind == "refined" and slices[REFINED].mask.sum() > 30
    assert slices[AXIAL].kind == "axial" and slices[AXIAL].mask.sum() > 3


@pytest.mark.parametrize("index", [REFINED, TARGET])
def test_label_is_the_simulators_artifact_mask_for_the_recorded_scene(slices: dict[int, SyntheticSlice],
                                                                       index: int) -> None:
    # Re-simulate the recorded scene independently with mrsim itself: same image, same mask.
    s = slices[index]
    m = s.meta
    needle_meta, seq = m["needle"], m["sequence"]
    assert isinstance(needle_meta, dict) and isinstance(seq, dict)
    les = m["lesion"]
    assert isinstance(les, dict)
    lesion = (Lesion.box(center_patient=les["center_patient"], size_mm=tuple(les["size_mm"]))
              if les["shape"] == "box" else Lesion.sphere(center_patient=les["center_patient"],
                                                          diameter_mm=les["diameter_mm"]))
    phantom = Phantom.breast(seed=int(m["phantom_seed"]), lesion=lesion)  # type: ignore[call-overload]
    sim = MRSimulator(phantom, field_strength_T=float(m["field_T"]),  # type: ignore[arg-type]
                      seed=int(m["phantom_seed"]))  # type: ignore[call-overload]
    needle = Needle(tip_patient=needle_meta["tip_patient"], direction_patient=needle_meta["direction_patient"],
                    length_mm=150.0, gauge=int(m["gauge"]))  # type: ignore[call-overload]
    sp = float(m["spacing_mm"])  # type: ignore[arg-type]
    params = SequenceParams(**{k: v for k, v in seq.items()})
    res = sim.slice(_pose(s), needle, shape=s.image.shape, spacing=(sp, sp),  # type: ignore[arg-type]
                    thickness_mm=float(m["thickness_mm"]), params=params,  # type: ignore[arg-type]
                    fiducials_patient=m["fiducials_patient"], noise_seed=int(m["noise_seed"]))  # type: ignore
    assert np.array_equal(res.image, s.image)
    assert np.array_equal(res.artifact_mask, s.mask)


def test_a_target_lesion_sits_at_the_needle_tip(slices: dict[int, SyntheticSlice]) -> None:
    s = slices[TARGET]
    les, nm = s.meta["lesion"], s.meta["needle"]
    assert isinstance(les, dict) and isinstance(nm, dict) and les.get("target") is True
    c, tip, d = (np.asarray(les["center_patient"]), np.asarray(nm["tip_patient"]), np.asarray(nm["direction_patient"]))
    ext = les["diameter_mm"] / 2 if les["shape"] == "sphere" else min(les["size_mm"]) / 2
    along = float((c - tip) @ d)
    across = float(np.linalg.norm((c - tip) - along * d))
    assert -1.0 * ext - 1e-6 <= along <= 1.5 * ext + 1e-6 and across <= 0.6 * ext + 1e-6
    assert s.kind == "refined" and s.mask.sum() > 30
    # Most slices keep a lesion elsewhere (a distractor), about a third have it at the tip.
    flags = [bool(generate_slice("train", i).meta["lesion"].get("target")) for i in range(40)]  # type: ignore
    assert 0.15 <= np.mean(flags) <= 0.55


def test_refined_label_lies_along_the_true_needle(slices: dict[int, SyntheticSlice]) -> None:
    s = slices[REFINED]
    nm = s.meta["needle"]
    assert isinstance(nm, dict)
    e = _to_pixel(s, np.asarray(nm["entry_patient"]))[:2]
    t = _to_pixel(s, np.asarray(nm["tip_patient"]))[:2]
    v, u = np.nonzero(s.mask)
    q = np.stack([u, v], 1).astype(float)
    ab = t - e
    tt = np.clip(((q - e) @ ab) / float(ab @ ab), 0.0, 1.0)
    dist = np.linalg.norm(q - (e + tt[:, None] * ab), axis=1)
    assert np.percentile(dist, 95) < 8.0  # pixels: the artefact hugs the physical needle
    # and runs parallel to it
    c = np.cov(q.T)
    _w, vecs = np.linalg.eigh(c)
    major = vecs[:, -1]
    cosang = abs(float(major @ ab)) / float(np.linalg.norm(ab))
    assert cosang > np.cos(np.radians(12.0))


def test_axial_label_is_where_the_needle_crosses_the_slice(slices: dict[int, SyntheticSlice]) -> None:
    s = slices[AXIAL]
    nm = s.meta["needle"]
    assert isinstance(nm, dict)
    pose = _pose(s)
    tip, d = np.asarray(nm["tip_patient"]), np.asarray(nm["direction_patient"])
    t = float((pose.position - tip) @ pose.normal) / float(d @ pose.normal)
    cross = _to_pixel(s, tip + t * d)[:2]
    v, u = np.nonzero(s.mask)
    assert np.hypot(u.mean() - cross[0], v.mean() - cross[1]) < 5.0


def test_generation_is_deterministic() -> None:
    a, b = generate_slice("val", 7), generate_slice("val", 7)
    assert np.array_equal(a.image, b.image) and np.array_equal(a.mask, b.mask) and a.meta == b.meta


def test_test_split_draws_from_ranges_training_never_sees() -> None:
    tr, te = SPLITS["train"], SPLITS["test"]
    assert not set(tr.gauges) & set(te.gauges)

    def overlaps(a: tuple[tuple[float, float], ...], b: tuple[tuple[float, float], ...]) -> bool:
        return any(lo1 < hi2 and lo2 < hi1 for lo1, hi1 in a for lo2, hi2 in b)

    for name in ("theta_deg", "TR_ms", "flip_deg", "bandwidth_hz_per_px", "noise_sigma", "thickness_mm"):
        assert not overlaps(getattr(tr, name), getattr(te, name)), name
    assert tr.phantom_seeds[1] <= te.phantom_seeds[0]
    s = generate_slice("test", 3)
    assert int(s.meta["gauge"]) in te.gauges  # type: ignore[call-overload]
    assert any(lo <= float(s.meta["theta_deg"]) <= hi for lo, hi in te.theta_deg)  # type: ignore[arg-type]


def test_calibration_split_never_touches_the_test_ranges_and_leaves_the_training_distribution() -> None:
    """``calib`` picks the epoch and thresholds: nothing of it may overlap test (else the choice looks at test),
    and each parameter reaches outside the training ranges (else it is "val" again)."""
    tr, ca, te = SPLITS["train"], SPLITS["calib"], SPLITS["test"]
    assert not set(ca.gauges) & set(te.gauges) and set(ca.gauges) - set(tr.gauges)

    def overlaps(a: tuple[tuple[float, float], ...], b: tuple[tuple[float, float], ...]) -> bool:
        return any(lo1 < hi2 and lo2 < hi1 for lo1, hi1 in a for lo2, hi2 in b)

    def covered(lo: float, hi: float, by: tuple[tuple[float, float], ...]) -> bool:
        return any(blo <= lo and hi <= bhi for blo, bhi in by)

    for name in ("theta_deg", "TR_ms", "flip_deg", "bandwidth_hz_per_px", "noise_sigma", "thickness_mm"):
        assert not overlaps(getattr(ca, name), getattr(te, name)), name
        assert not all(covered(lo, hi, getattr(tr, name)) for lo, hi in getattr(ca, name)), name
    seeds = (tr.phantom_seeds, SPLITS["val"].phantom_seeds, te.phantom_seeds)
    assert all(ca.phantom_seeds[1] <= lo or hi <= ca.phantom_seeds[0] for lo, hi in seeds)
    s = generate_slice("calib", 5)
    assert s.meta["split"] == "calib" and int(s.meta["gauge"]) in ca.gauges  # type: ignore[call-overload]
    assert not np.array_equal(s.image, generate_slice("val", 5).image)


def test_set_round_trips_and_exports_coco(slices: dict[int, SyntheticSlice], tmp_path: Path) -> None:
    items = [slices[i] for i in (NEEDLE_FREE, REFINED, AXIAL)]
    ds = SyntheticSet(images=np.stack([s.image for s in items]), masks=np.stack([s.mask for s in items]),
                      kinds=[s.kind for s in items], meta=[s.meta for s in items])
    back = SyntheticSet.load(ds.save(tmp_path / "d.npz"))
    assert np.array_equal(back.images, ds.images) and np.array_equal(back.masks, ds.masks)
    assert back.kinds == ds.kinds and back.meta == ds.meta
    (tmp_path / "coco.json").write_text(json.dumps(ds.to_coco()))
    coco = COCO(str(tmp_path / "coco.json"))
    assert len(coco.getImgIds()) == 3 and len(coco.getAnnIds()) == 2  # the needle-free slice has none
    ann = coco.loadAnns(coco.getAnnIds(catIds=[2]))[0]
    assert np.array_equal(coco.annToMask(ann).astype(bool), slices[REFINED].mask)
