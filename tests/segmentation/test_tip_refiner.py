"""The learned tip refiner: its patch geometry, its weight files, and the shipped one against the offset table on
freshly simulated refined slices from phantoms it was not trained or tested on."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tracker_core.geometry import SlicePose, invert_affine
from tracker_core.segmentation import SegmenterError, TipRefiner, load_tip_refiner, save_tip_refiner
from tracker_core.segmentation.tip_refiner import (
    DEFAULT_TIP_REFINER,
    PATCH_ACROSS_MM,
    PATCH_ALONG_MM,
    TipRefinerNet,
    tip_patch,
    tip_scalars,
)
from tracker_core.segmentation.weight_files import file_sha256

B0 = np.array([0.0, 0.0, -1.0])


def _oblique_T() -> np.ndarray:
    pose = SlicePose.from_normal(np.array([5.0, -10.0, 3.0]), np.array([0.3, 0.2, 0.93]),
                                 read_hint=np.array([1.0, -0.4, 0.0]))
    return pose.T_patient_pixel((192, 192), (1.5, 1.5))


def test_the_patch_samples_the_image_where_the_grid_says() -> None:
    """One bright pixel placed at the patient point of grid node (i, j), found through the full 4×4 inverse of
    the slice affine (not the patch's own least squares): the patch peaks at that node, with the pixel's
    value, in both channels."""
    T = _oblique_T()
    n = np.cross(T[:3, 0], T[:3, 1])
    n /= np.linalg.norm(n)
    axis = np.array([0.9, 0.1, -0.2])
    a = axis - (axis @ n) * n
    a /= np.linalg.norm(a)
    across = np.cross(n, a)
    tip_px = np.array([100.0, 90.0, 0.0, 1.0])
    tip = (T @ tip_px)[:3]
    i, j = 20, 4  # PATCH_ALONG_MM[20] = -3 mm, PATCH_ACROSS_MM[4] = -1.5 mm: both on the 0.75 mm grid
    p = tip + PATCH_ALONG_MM[i] * a + PATCH_ACROSS_MM[j] * across
    u, v, w, _ = invert_affine(T) @ np.append(p, 1.0)
    assert abs(w) < 1e-9
    img = np.zeros((192, 192))
    prob = np.zeros((192, 192))
    # the point falls between pixels in general: put the bilinear weights' mass on its four neighbours
    u0, v0 = int(np.floor(u)), int(np.floor(v))
    for du, dv in ((0, 0), (1, 0), (0, 1), (1, 1)):  # bilinear weights sum to 1: the sample there is exactly 1
        img[v0 + dv, u0 + du] = 1.0
        prob[v0 + dv, u0 + du] = 0.5
    x = tip_patch(img, prob, T, tip, axis)
    assert x.shape == (2, len(PATCH_ALONG_MM), len(PATCH_ACROSS_MM))
    assert x.dtype == np.float32
    assert np.isclose(x[0, i, j], 1.0, atol=1e-5) and np.isclose(x[1, i, j], 0.5, atol=1e-5)
    # nodes 4.5 mm (3 px) or more from the point along a grid axis lie more than 1 px from each of the four
    # pixels in u or in v (the grid is oblique to the pixels), outside bilinear reach: zero there
    far = np.ones_like(x[0], dtype=bool)
    far[max(i - 5, 0):i + 6, max(j - 5, 0):j + 6] = False
    assert np.all(x[0][far] == 0.0)


def test_the_patch_refuses_an_axis_perpendicular_to_the_slice_and_mismatched_maps() -> None:
    T = _oblique_T()
    n = np.cross(T[:3, 0], T[:3, 1])
    with pytest.raises(ValueError, match="perpendicular"):
        tip_patch(np.zeros((192, 192)), np.zeros((192, 192)), T, T[:3, 3], n)
    with pytest.raises(ValueError, match="one shape"):
        tip_patch(np.zeros((192, 192)), np.zeros((96, 192)), T, T[:3, 3], T[:3, 0])


def test_scalars_carry_cos_theta_and_the_readout_relation() -> None:
    T = _oblique_T()
    read = T[:3, 1] / np.linalg.norm(T[:3, 1])
    z = tip_scalars(read, T, B0)  # the needle along the readout, toward the tip
    assert np.isclose(z[0], abs(read @ B0), atol=1e-6)
    assert z[1:].tolist() == [1.0, 0.0, 0.0]
    z = tip_scalars(-read, T, B0)
    assert z[1:].tolist() == [0.0, 1.0, 0.0]


def _tiny_refiner(tmp_path: Path, name: str = "r.pt") -> Path:
    torch.manual_seed(0)
    return save_tip_refiner(tmp_path / name, TipRefinerNet(), (-6.0, 3.0), "0" * 64, meta={"note": "test"})


def test_a_saved_refiner_loads_back_and_gives_the_same_offsets_clipped_to_its_range(tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = TipRefinerNet()
    wide = load_tip_refiner(save_tip_refiner(tmp_path / "wide.pt", net, (-1e6, 1e6), "a" * 64))
    p = save_tip_refiner(tmp_path / "r.pt", net, (-0.01, 0.01), "a" * 64)
    ref = load_tip_refiner(p)
    assert ref.segmenter_sha256 == "a" * 64 and ref.offset_range_mm == (-0.01, 0.01)
    rng = np.random.default_rng(1)
    img = rng.normal(100, 10, (192, 192))
    prob = rng.random((192, 192)).astype(np.float32)
    T = _oblique_T()
    axis = np.array([0.9, 0.1, -0.2])
    tip = (T @ np.array([96.0, 96.0, 0.0, 1.0]))[:3]
    got = ref.offset_mm(img, prob, T, tip, axis, B0)
    direct = TipRefiner(net, (-1e6, 1e6), "a" * 64).offset_mm(img, prob, T, tip, axis, B0)
    assert abs(direct) > 0.01  # so the clip below is exercised, and the unclipped round trip checks the weights
    assert wide.offset_mm(img, prob, T, tip, axis, B0) == direct
    assert got == float(np.clip(direct, -0.01, 0.01))
    # any dtype or scale of the image gives the same offset (normalised as the segmenter normalises)
    assert np.isclose(ref.offset_mm((img * 40).astype(np.uint16), prob, T, tip, axis, B0), got, atol=1e-6)


@pytest.mark.parametrize("damage, message", [
    ("missing", "not found"),
    ("garbage", "not a readable torch weight file"),
    ("format", "not a tip refiner file"),
    ("version", "format_version"),
    ("shape", "do not match the tip refiner's architecture"),
    ("nan", "NaN or infinite"),
    ("range", "offset_range_mm"),
    ("sha", "segmenter_sha256"),
])
def test_a_corrupted_or_mismatched_refiner_file_is_a_clear_error(tmp_path: Path, damage: str, message: str) -> None:
    p = _tiny_refiner(tmp_path)
    blob = torch.load(p, weights_only=True)
    if damage == "missing":
        p = tmp_path / "absent.pt"
    elif damage == "garbage":
        p.write_bytes(b"not a zip" * 10)
    else:
        if damage == "format":
            blob["format"] = "needle-console/needle-unet"
        elif damage == "version":
            blob["format_version"] = 99
        elif damage == "shape":
            k = next(iter(blob["state_dict"]))
            blob["state_dict"][k] = torch.zeros(3, 3)
        elif damage == "nan":
            k = next(iter(blob["state_dict"]))
            blob["state_dict"][k] = torch.full_like(blob["state_dict"][k], float("nan"))
        elif damage == "range":
            blob["offset_range_mm"] = [1.0]
        elif damage == "sha":
            blob["segmenter_sha256"] = "abc"
        torch.save(blob, p)
    with pytest.raises(SegmenterError, match=message) as err:
        load_tip_refiner(p)
    assert p.name in str(err.value)


def test_the_shipped_refiner_is_for_the_shipped_segmenter() -> None:
    from tracker_core.segmentation import DEFAULT_WEIGHTS, load_segmenter

    ref = load_tip_refiner()
    assert ref.segmenter_sha256 == file_sha256(DEFAULT_WEIGHTS)
    seg = load_segmenter()
    assert getattr(seg, "weights_sha256", None) == ref.segmenter_sha256
    assert DEFAULT_TIP_REFINER.stat().st_size < 1_000_000


@pytest.mark.slow
def test_the_shipped_refiner_beats_the_offset_table_on_fresh_phantoms() -> None:
    """Refined slices simulated and segmented as the tracker makes them, from two phantoms neither training
    (20000–20023) nor its held-out test (30000–30007) used: the refiner's along-needle tip error is smaller than
    the table's, and its median is within a millimetre."""
    from tracker_core.tracking.refiner_training import generate_samples

    data = generate_samples("tip", 16, seed=12345, phantom_seeds=(40001, 40002))
    ref = load_tip_refiner()
    with torch.no_grad():
        pred = ref.net(torch.from_numpy(data.patches), torch.from_numpy(data.scalars)).numpy()
    err = np.clip(pred, *ref.offset_range_mm) - data.targets
    assert np.mean(np.abs(err)) < np.mean(np.abs(data.baseline_errors))
    assert np.median(np.abs(err)) < 1.0
