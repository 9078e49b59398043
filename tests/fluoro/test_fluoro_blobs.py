"""LoG detection of the end-effector spheres on simulated C-arm images."""

from __future__ import annotations

import numpy as np
import pytest
from fluoro_helpers import small_carm

from tracker_core.fluoro import attenuation_image, detect_blobs, expected_radius_px, snap_to_blob
from tracker_core.fluoro.phantoms import build_scene
from tracker_core.fluoro.registration import detect_spheres


@pytest.mark.parametrize("phantom,angles", [("printed", (0.0, 0.0)), ("spine", (-60.0, 0.0)), ("spine", (45.0, 0.0))])
def test_spheres_found_with_subpixel_centres_and_targets_rejected_by_size(layout, phantom, angles) -> None:
    rng = np.random.default_rng(4)
    scene = build_scene(phantom, layout, rng)
    cam = small_carm()
    img = cam.acquire(scene.phantom, *angles, rng)
    blobs = detect_spheres(img.intensity(), img.view_dicom, 5.0)
    truth = img.view_true.project(scene.spheres_patient)
    visible = img.view_true.in_image(truth, margin_px=8)
    # every visible sphere found, nothing else (2 mm targets, bone and box edges are not 5 mm spheres)
    d = np.linalg.norm(truth[visible][:, None] - np.array([b.uv for b in blobs])[None], axis=2)
    nearest = d.min(axis=1)
    separated = [np.min(np.delete(np.linalg.norm(truth - t, axis=1), k)) > 16 for k, t in enumerate(truth)]
    assert np.all(nearest[np.array(separated)[visible]] < 0.25), nearest  # sub-pixel (5 px radius spheres)
    assert len(blobs) <= int(visible.sum())
    targets = img.view_true.project(scene.targets_patient)
    for b in blobs:
        assert np.min(np.linalg.norm(targets - b.uv, axis=1)) > 3.0


def test_full_size_1024_image_detects_five_spheres_to_a_tenth_of_a_pixel(layout) -> None:
    from tracker_core.fluoro.sim_carm import SimulatedCArm

    rng = np.random.default_rng(11)
    scene = build_scene("printed", layout, rng)
    img = SimulatedCArm().acquire(scene.phantom, -90.0, 0.0, rng)
    blobs = detect_spheres(img.intensity(), img.view_dicom, 5.0)
    truth = img.view_true.project(scene.spheres_patient)
    assert len(blobs) == 5
    err = np.min(np.linalg.norm(truth[:, None] - np.array([b.uv for b in blobs])[None], axis=2), axis=1)
    assert np.all(err < 0.1), err
    # the target balls can be snapped to from a click two pixels off
    att = attenuation_image(img.intensity())
    r = expected_radius_px(img.view_dicom, 2.0)
    t = img.view_true.project(scene.targets_patient[:1])[0]
    snapped = snap_to_blob(att, t + np.array([2.0, -1.5]), r)
    assert snapped is not None and np.linalg.norm(snapped - t) < 0.2


def test_blob_on_flat_background_and_empty_image() -> None:
    yy, xx = np.mgrid[0:120, 0:140].astype(float)
    img = 0.3 + 0.002 * xx + 2.0 * np.sqrt(np.clip(64 - (xx - 70.3) ** 2 - (yy - 50.6) ** 2, 0, None)) / 8
    blobs = detect_blobs(img, 8.0)
    assert len(blobs) == 1
    assert abs(blobs[0].u - 70.3) < 0.05 and abs(blobs[0].v - 50.6) < 0.05
    assert abs(blobs[0].radius_px / 8.0 - 1) < 0.2
    assert detect_blobs(np.zeros((100, 100)), 8.0) == []
    with pytest.raises(ValueError, match="2D"):
        detect_blobs(np.zeros((4, 4, 4)), 3.0)


def test_small_ball_overlapping_the_rim_does_not_pull_the_centre() -> None:
    yy, xx = np.mgrid[0:120, 0:140].astype(float)

    def chord(u: float, v: float, r: float, amp: float) -> np.ndarray:
        return amp * np.sqrt(np.clip(r * r - (xx - u) ** 2 - (yy - v) ** 2, 0, None))

    img = 0.5 + chord(70.3, 60.6, 13.0, 0.25) + chord(70.3 + 15.0, 60.6 + 3.0, 5.0, 0.25)
    img += np.random.default_rng(0).normal(0, 0.01, img.shape)
    big = [b for b in detect_blobs(img, 13.0) if b.radius_px > 9]
    assert len(big) == 1
    assert abs(big[0].u - 70.3) < 0.1 and abs(big[0].v - 60.6) < 0.1
    centroid_only = next(b for b in detect_blobs(img, 13.0, fit_model=False) if b.radius_px > 9)
    assert abs(centroid_only.u - 70.3) > 0.2  # what the cross-check protects against
