"""The learned cross-section centre refiner: its frame and patch, its weight files, and the shipped one against
the mask's centroid on freshly simulated cross-sections from phantoms it was not trained or tested on."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tracker_core.geometry import SlicePose, invert_affine
from tracker_core.segmentation import SegmenterError, load_centre_refiner, save_centre_refiner
from tracker_core.segmentation.centre_refiner import (
    PATCH_MM,
    CentreRefiner,
    CentreRefinerNet,
    centre_frame,
    centre_patch,
    centre_scalars,
)

B0 = np.array([0.0, 0.0, -1.0])


def _cross_section_T(normal: tuple[float, float, float] = (0.95, -0.25, 0.1)) -> np.ndarray:
    pose = SlicePose.from_normal(np.array([20.0, -8.0, 4.0]), np.array(normal), read_hint=np.array([0.0, 0.0, 1.0]))
    return pose.normalized_for_access_i().T_patient_pixel((192, 192), (1.5, 1.5))


def test_the_frame_is_b0s_projection_and_its_perpendicular_in_the_slice() -> None:
    T = _cross_section_T()
    e1, e2, n = centre_frame(T, B0)
    assert np.isclose(e1 @ n, 0, atol=1e-12) and np.isclose(e2 @ n, 0, atol=1e-12)
    assert np.isclose(e1 @ e2, 0, atol=1e-12) and np.allclose(np.cross(n, e1), e2)
    proj = B0 - (B0 @ n) * n
    assert np.allclose(e1, proj / np.linalg.norm(proj))
    # B0 along the slice normal: no projection, the readout instead
    T_ax = SlicePose.from_normal(np.zeros(3), np.array([0.0, 0.0, 1.0]),
                                 read_hint=np.array([0.0, 1.0, 0.0])).T_patient_pixel((192, 192), (1.5, 1.5))
    e1, _, _ = centre_frame(T_ax, B0)
    read = T_ax[:3, 1] / np.linalg.norm(T_ax[:3, 1])
    assert np.allclose(e1, read)


def test_the_patch_samples_the_image_where_the_grid_says() -> None:
    T = _cross_section_T()
    e1, e2, _ = centre_frame(T, B0)
    c = (T @ np.array([90.0, 101.0, 0.0, 1.0]))[:3]
    i, j = 5, 11
    u, v, w, _ = invert_affine(T) @ np.append(c + PATCH_MM[i] * e1 + PATCH_MM[j] * e2, 1.0)
    assert abs(w) < 1e-9
    img = np.zeros((192, 192))
    u0, v0 = int(np.floor(u)), int(np.floor(v))
    img[v0:v0 + 2, u0:u0 + 2] = 1.0
    x = centre_patch(img, 0.25 * img, T, c, e1, e2)
    assert x.shape == (2, len(PATCH_MM), len(PATCH_MM))
    assert np.isclose(x[0, i, j], 1.0, atol=1e-5) and np.isclose(x[1, i, j], 0.25, atol=1e-5)
    far = np.ones_like(x[0], dtype=bool)
    far[max(i - 5, 0):i + 6, max(j - 5, 0):j + 6] = False
    assert np.all(x[0][far] == 0.0)


def test_scalars_carry_cos_theta_and_the_readout_in_the_frame() -> None:
    T = _cross_section_T()
    e1, e2, n = centre_frame(T, B0)
    z = centre_scalars(T, n, B0, e1, e2)
    read = T[:3, 1] / np.linalg.norm(T[:3, 1])
    assert np.isclose(z[0], abs(n @ B0), atol=1e-6)
    assert np.allclose(z[1:], [read @ e1, read @ e2], atol=1e-6)


def test_a_refined_centre_stays_in_the_slice_and_within_its_largest_offset(tmp_path: Path) -> None:
    torch.manual_seed(3)
    net = CentreRefinerNet()
    with torch.no_grad():
        net.head[-1].bias.copy_(torch.tensor([30.0, -40.0]))  # a wild answer: 50 mm
    p = save_centre_refiner(tmp_path / "c.pt", net, 2.0, "b" * 64)
    ref = load_centre_refiner(p)
    assert isinstance(ref, CentreRefiner) and ref.max_offset_mm == 2.0
    T = _cross_section_T()
    c = (T @ np.array([96.0, 96.0, 0.0, 1.0]))[:3]
    rng = np.random.default_rng(0)
    got = ref.centre_patient(rng.normal(100, 5, (192, 192)), rng.random((192, 192)), T, c, [1.0, 0.0, 0.0], B0)
    n = np.cross(T[:3, 0], T[:3, 1])
    assert abs((got - c) @ n) < 1e-9
    assert np.isclose(np.linalg.norm(got - c), 2.0)


@pytest.mark.parametrize("damage, message", [
    ("garbage", "not a readable torch weight file"),
    ("format", "not a centre refiner file"),
    ("shape", "do not match the centre refiner's architecture"),
    ("offset", "max_offset_mm"),
])
def test_a_corrupted_or_mismatched_centre_refiner_file_is_a_clear_error(tmp_path: Path, damage: str,
                                                                        message: str) -> None:
    p = save_centre_refiner(tmp_path / "c.pt", CentreRefinerNet(), 3.0, "c" * 64)
    blob = torch.load(p, weights_only=True)
    if damage == "garbage":
        p.write_bytes(b"\x00" * 64)
    else:
        if damage == "format":
            blob["format"] = "needle-console/tip-refiner"
        elif damage == "shape":
            k = next(iter(blob["state_dict"]))
            blob["state_dict"][k] = torch.zeros(1)
        elif damage == "offset":
            blob["max_offset_mm"] = -1.0
        torch.save(blob, p)
    with pytest.raises(SegmenterError, match=message) as err:
        load_centre_refiner(p)
    assert p.name in str(err.value)


@pytest.mark.slow
def test_the_shipped_centre_refiner_beats_the_centroid_on_fresh_phantoms() -> None:
    """Cross-sections planned, simulated, segmented and gated as the tracker does, from two phantoms neither
    training nor its held-out test used: the refined centres lie closer to the needle's crossing than the
    masks' centroids, on average and in the median."""
    from tracker_core.tracking.refiner_training import generate_samples

    data = generate_samples("centre", 24, seed=54321, phantom_seeds=(40001, 40002))
    ref = load_centre_refiner()
    with torch.no_grad():
        pred = ref.net(torch.from_numpy(data.patches), torch.from_numpy(data.scalars)).numpy()
    norms = np.linalg.norm(pred, axis=1, keepdims=True)
    pred = pred * np.minimum(1.0, ref.max_offset_mm / np.maximum(norms, 1e-12))
    err = np.linalg.norm(pred - data.targets, axis=1)
    base = np.linalg.norm(data.baseline_errors, axis=1)
    assert err.mean() < base.mean() and np.median(err) < np.median(base)
