"""Display planes, click picking and orientation letters: the geometry the operator relies on."""

from __future__ import annotations

import numpy as np
import pytest

from console.ui.mpr import crop_around, crop_to_tissue, extract_plane, intensity_window, n_slices, slice_index_of
from console.ui.overlays import SliceMarks, letters_for, orientation_letters, render_slice, window_level
from console.ui.picking import plane_placement, ray_hits_plane
from tracker_core.geometry import rotation_from_quat_wxyz, transform_points
from tracker_core.volume import Volume


def _volume(directions: np.ndarray | None = None) -> Volume:
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 100, (7, 9, 11)).astype(np.float32)  # [k, j, i]
    return Volume.from_axes(a, (-10.0, 5.0, 20.0), (1.5, 2.0, 3.0), directions)


@pytest.mark.parametrize("directions", [None, np.diag([-1.0, -1.0, 1.0]), np.diag([1.0, -1.0, -1.0])])
@pytest.mark.parametrize("plane", ["axial", "coronal", "sagittal"])
def test_planes_are_display_oriented_and_carry_their_geometry(directions: np.ndarray | None, plane: str) -> None:
    vol = _volume(directions)
    idx = n_slices(vol, plane) // 2  # type: ignore[arg-type]
    pi = extract_plane(vol, plane, idx)  # type: ignore[arg-type]
    col = pi.T_patient_pixel[:3, 0] / np.linalg.norm(pi.T_patient_pixel[:3, 0])
    row = pi.T_patient_pixel[:3, 1] / np.linalg.norm(pi.T_patient_pixel[:3, 1])
    want_col, want_row = {"axial": ((1, 0, 0), (0, 1, 0)), "coronal": ((1, 0, 0), (0, 0, -1)),
                          "sagittal": ((0, 1, 0), (0, 0, -1))}[plane]
    assert np.allclose(col, want_col) and np.allclose(row, want_row)
    # every pixel shows the voxel at the patient point its T_patient_pixel names
    h, w = pi.shape
    vv, uu = np.mgrid[0:h, 0:w]
    P = transform_points(pi.T_patient_pixel, np.stack([uu.ravel(), vv.ravel(), np.zeros(h * w)], axis=1))
    assert np.allclose(vol.sample(P, order=0), pi.image.ravel())


def test_slice_index_of_finds_the_plane_through_a_point() -> None:
    vol = _volume(np.diag([-1.0, -1.0, 1.0]))
    p = transform_points(vol.T_patient_voxel, np.array([4.0, 6.0, 2.0]))
    assert slice_index_of(vol, "axial", p) == 2
    assert slice_index_of(vol, "coronal", p) == 6
    assert slice_index_of(vol, "sagittal", p) == 4
    with pytest.raises(IndexError, match="axial slice index 99"):
        extract_plane(vol, "axial", 99)


def test_crop_keeps_geometry_and_drops_air() -> None:
    a = np.zeros((20, 30, 40), dtype=np.float32)
    a[5:9, 10:14, 20:25] = 500.0
    vol = Volume.from_axes(a, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    c = crop_to_tissue(vol, margin_mm=2.0)
    assert c.array.shape == (8, 8, 9)
    assert np.isclose(vol.sample(c.T_patient_voxel[:3, 3]), c.array[0, 0, 0])
    w, lv = intensity_window(a)
    assert w > 0 and 0 < lv < 500


def test_click_ray_hits_the_pixel_it_points_at() -> None:
    vol = _volume(np.diag([-1.0, 1.0, -1.0]))
    pi = extract_plane(vol, "coronal", 4)
    pl = plane_placement(pi.T_patient_pixel, pi.shape)
    R = rotation_from_quat_wxyz(pl.wxyz)
    h, w = pi.shape
    # viser's image plane: pixel (c, r) centre at local ((c+.5)/W − .5)·render_width, ((r+.5)/H − .5)·render_height
    for c, r in ((0, 0), (w - 1, h - 1), (3, 5)):
        local = np.array([((c + 0.5) / w - 0.5) * pl.render_width, ((r + 0.5) / h - 0.5) * pl.render_height, 0.0])
        world = R @ local + np.asarray(pl.position)
        assert np.allclose(world, transform_points(pi.T_patient_pixel, np.array([c, r, 0.0])))
        origin = world + 300.0 * R[:, 2]
        hit = ray_hits_plane(origin, world - origin, pi.T_patient_pixel, pi.shape)
        assert hit is not None and np.allclose(hit[0], world) and np.allclose(hit[1:], (c, r))
    assert ray_hits_plane(np.zeros(3), R[:, 0], pi.T_patient_pixel, pi.shape) is None  # parallel
    far = np.asarray(pl.position) + 10 * pl.render_width * R[:, 0]
    assert ray_hits_plane(far + 50 * R[:, 2], -R[:, 2], pi.T_patient_pixel, pi.shape) is None  # misses


def test_orientation_letters() -> None:
    assert letters_for(np.array([1.0, 0, 0])) == "L"
    assert letters_for(np.array([0, -1.0, 0])) == "A"
    assert letters_for(np.array([0, 0, -1.0])) == "F"
    assert letters_for(np.array([0.8, 0, 0.6])) == "LH"
    vol = _volume()
    ax = orientation_letters(extract_plane(vol, "axial", 1).T_patient_pixel)
    assert ax == {"left": "R", "right": "L", "top": "A", "bottom": "P"}
    sag = orientation_letters(extract_plane(vol, "sagittal", 1).T_patient_pixel)
    assert sag == {"left": "A", "right": "P", "top": "H", "bottom": "F"}


def test_window_level_and_overlay_colours() -> None:
    img = np.linspace(0, 200, 64 * 64).reshape(64, 64)
    g = window_level(img, 100.0, 100.0)
    assert g[0, 0] == 0 and g[-1, -1] == 255 and g.dtype == np.uint8
    with pytest.raises(ValueError, match="window must be > 0"):
        window_level(img, 0.0, 10.0)
    T = np.eye(4)
    entry, tip = np.array([10.0, 32.0, 0.0]), np.array([50.0, 32.0, 0.0])
    mask = np.zeros((64, 64), dtype=bool)
    mask[30:35, 10:50] = True
    out = render_slice(np.zeros((64, 64)), T, window=1.0, level=0.5, scale=2,
                       marks=SliceMarks(masks=mask, entry=entry, tip=tip))
    assert out.shape == (128, 128, 3) and out.dtype == np.uint8
    ex, ey = round((entry[0] + 0.5) * 2 - 0.5), round((entry[1] + 0.5) * 2 - 0.5)
    tx, ty = round((tip[0] + 0.5) * 2 - 0.5), round((tip[1] + 0.5) * 2 - 0.5)
    r, g_, b = (int(x) for x in out[ey, ex])
    assert r > 200 and g_ < 80  # entry red
    r, g_, b = (int(x) for x in out[ty, tx])
    assert r > 200 and g_ > 180 and b < 80  # tip yellow
    with pytest.raises(ValueError, match="2D image"):
        render_slice(np.zeros((4, 4, 3)), T, window=1.0, level=0.0)


@pytest.mark.parametrize("seed", range(6))
def test_live_slices_are_flipped_for_display_without_moving_pixels(seed: int) -> None:
    from console.ui.mpr import display_oriented
    from tracker_core.geometry import SlicePose

    rng = np.random.default_rng(seed)
    n = rng.normal(size=3)
    pose = SlicePose.from_normal(rng.normal(size=3) * 20, n / np.linalg.norm(n))
    T = pose.T_patient_pixel((5, 7), (1.5, 2.0))
    img = rng.uniform(size=(5, 7))
    mask = img > 0.5
    out, T2, (m2,) = display_oriented(img, T, [mask])
    h, w = out.shape
    vv, uu = np.mgrid[0:h, 0:w]
    P2 = transform_points(T2, np.stack([uu.ravel(), vv.ravel(), np.zeros(h * w)], axis=1))
    uvw = transform_points(np.linalg.inv(T), P2)
    assert np.allclose(uvw[:, 2], 0.0) and np.allclose(uvw[:, :2], np.round(uvw[:, :2]))
    src = np.round(uvw[:, :2]).astype(int)
    assert np.allclose(out.ravel(), img[src[:, 1], src[:, 0]])
    assert np.array_equal(m2.ravel(), mask[src[:, 1], src[:, 0]])
    nz = abs(T[2, 2]) > 0.7
    down = np.array([0.0, 1.0, 0.0]) if nz else np.array([0.0, 0.0, -1.0])
    assert float(T2[:3, 1] @ down) >= 0


def test_near_sagittal_live_slice_reads_like_a_sagittal_view() -> None:
    from console.ui.mpr import display_oriented
    from tracker_core.geometry import SlicePose

    pose = SlicePose.from_normal((0.0, 0.0, 0.0), (0.97, 0.1, 0.2))
    T = pose.T_patient_pixel((6, 8), (1.0, 1.0))
    _, T2, _ = display_oriented(np.zeros((6, 8)), T, [])
    assert orientation_letters(T2) == {"left": "A", "right": "P", "top": "H", "bottom": "F"}


def test_crop_around_keeps_pixels_at_their_patient_positions() -> None:
    rng = np.random.default_rng(4)
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = 1.5 * R[:, 0], 1.2 * R[:, 1], R[:, 2]
    T[:3, 3] = [10.0, -20.0, 5.0]
    img = rng.normal(size=(160, 200))

    def at(Tm: np.ndarray, u: float, v: float) -> np.ndarray:  # pixel (column u, row v) → patient mm
        return Tm[:3, 3] + u * Tm[:3, 0] + v * Tm[:3, 1]

    a, b = at(T, 60, 50), at(T, 90, 70) + 3.0 * R[:, 2]  # the second 3 mm off the plane
    sub, Tc, (rows, cols) = crop_around(img, T, [a, b], margin_mm=12.0, min_side_mm=20.0)
    assert np.array_equal(sub, img[rows, cols])
    for u, v in ((0, 0), (7, 3), (sub.shape[1] - 1, sub.shape[0] - 1)):  # same pixel, same patient point
        assert np.allclose(at(Tc, u, v), at(T, u + cols.start, v + rows.start))
    # both points inside, with the margin on each side (12 mm = 8 columns, 10 rows)
    assert cols.start <= 60 - 8 and cols.stop >= 90 + 8 and rows.start <= 50 - 10 and rows.stop >= 70 + 10
    assert sub.shape[1] < img.shape[1] and sub.shape[0] < img.shape[0]
    # one point: grown to the minimum side (80 mm = 54 columns, 67 rows) and clipped at the image's edge
    sub1, _, (_, c1) = crop_around(img, T, [at(T, 2, 80)], margin_mm=5.0, min_side_mm=80.0)
    assert c1.start == 0 and sub1.shape[1] >= 80 / 1.5 / 2 and sub1.shape[0] >= 80 / 1.2
    # nothing to keep: the whole slice
    whole, Tw, _ = crop_around(img, T, [])
    assert whole.shape == img.shape and np.allclose(Tw, T)
    far, _, _ = crop_around(img, T, [at(T, -500, -500)], margin_mm=5.0, min_side_mm=10.0)
    assert far.shape == img.shape
