"""Where the needle appears: patient and pixel frames, axial and oblique slices, the volume."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tracker_core.geometry import SlicePose, pca, rotation_about_axis
from tracker_core.mrsim import MRSimulator, Needle, Phantom, SequenceParams

QUIET = SequenceParams.bssfp_2d(noise_sigma=0.0)


@pytest.fixture(scope="module")
def sim() -> MRSimulator:
    return MRSimulator(Phantom.breast(seed=1), seed=1)


def oblique_needle() -> Needle:
    """From the lateral-anterior skin toward the default lesion, at ~60° to B0 and oblique to every axis."""
    tip = np.array([10.0, -15.0, 5.0])
    d = np.array([-0.75, 0.45, -0.48])
    return Needle(tip_patient=tip, direction_patient=d, gauge=14, length_mm=150.0)


def test_entry_point_is_on_the_skin_and_on_the_axis(sim: MRSimulator) -> None:
    n = oblique_needle()
    e = n.entry_in(sim.phantom)
    assert e is not None
    # on the axis
    off = (e - n.tip_patient) - ((e - n.tip_patient) @ n.direction_patient) * n.direction_patient
    assert np.linalg.norm(off) < 1e-6
    # just outside is air, just inside is tissue
    assert not sim.phantom.contains((e - 0.05 * n.direction_patient)[None, :])[0]
    assert sim.phantom.contains((e + 0.05 * n.direction_patient)[None, :])[0]
    outside = Needle(tip_patient=(0.0, -130.0, 0.0), direction_patient=(0.0, 1.0, 0.0), length_mm=10.0)
    assert outside.entry_in(sim.phantom) is None


@pytest.mark.parametrize("tilt_deg", [0.0, 25.0])
def test_cross_section_artifact_is_centred_on_the_needle(sim: MRSimulator, tilt_deg: float) -> None:
    n = oblique_needle()
    centre = n.tip_patient - 20.0 * n.direction_patient
    tilt = rotation_about_axis(np.cross(n.direction_patient, [0.0, 0.0, 1.0]), math.radians(tilt_deg))
    normal = tilt @ n.direction_patient
    pose = SlicePose.from_normal(centre, normal, read_hint=(0.0, 1.0, 0.0))
    # a high readout bandwidth keeps the pile-up shift small, so the void is centred on the needle
    prm = SequenceParams.bssfp_2d(noise_sigma=0.0, bandwidth_hz_per_px=4000.0)
    res = sim.slice(pose, n, params=prm)
    assert res.artifact_mask.sum() > 5
    vs, us = np.nonzero(res.artifact_mask)
    # where the axis crosses the plane, in pixels
    T = res.T_patient_pixel
    s = float((pose.position - n.tip_patient) @ pose.normal / (n.direction_patient @ pose.normal))
    hit = n.tip_patient + s * n.direction_patient
    uvw = np.linalg.solve(T, np.r_[hit, 1.0])[:3]
    assert abs(uvw[2]) < 1e-6
    assert math.hypot(us.mean() - uvw[0], vs.mean() - uvw[1]) < 1.5
    # and the truth's pixel coordinates agree with the same transform
    t = res.truth
    assert t is not None
    np.testing.assert_allclose((T @ np.r_[t.tip_pixel, t.tip_offplane_mm, 1.0])[:3], n.tip_patient, atol=1e-9)
    np.testing.assert_allclose((T @ np.r_[t.entry_pixel, t.entry_offplane_mm, 1.0])[:3], t.entry_patient, atol=1e-9)


def test_oblique_slice_along_the_needle_shows_it_along_its_axis_up_to_the_tip(sim: MRSimulator) -> None:
    n = oblique_needle()
    # the plane containing the needle and (as far as possible) B0: the refined slice of the tracker
    normal = np.cross(n.direction_patient, [0.0, 0.0, 1.0])
    pose = SlicePose.from_normal(n.tip_patient - 15.0 * n.direction_patient, normal, read_hint=n.direction_patient)
    res = sim.slice(pose, n, params=QUIET)
    t = res.truth
    assert t is not None and t.inserted
    assert abs(t.tip_offplane_mm) < 1e-6 and abs(t.entry_offplane_mm) < 1e-6
    vs, us = np.nonzero(res.artifact_mask)
    assert us.size > 40
    pts = np.stack([us, vs], 1).astype(float)
    axis_px = t.tip_pixel - t.entry_pixel
    axis_px /= np.linalg.norm(axis_px)
    fit = pca(pts, orient=axis_px)
    assert math.degrees(math.acos(min(1.0, abs(float(fit.axis @ axis_px))))) < 3.0
    # every artifact pixel lies near the physical line, and the artifact stops near the physical tip
    rel = pts - t.entry_pixel
    perp = np.abs(rel[:, 0] * axis_px[1] - rel[:, 1] * axis_px[0])
    assert float(np.percentile(perp, 95)) * 1.5 < 10.0  # mm
    along = rel @ axis_px
    tip_along = float((t.tip_pixel - t.entry_pixel) @ axis_px)
    assert abs(float(along.max()) - tip_along) * 1.5 < 8.0  # artifact end within 8 mm of the physical tip
    assert float(along.min()) * 1.5 > -8.0  # and it starts at the skin, not in the air


def test_needle_outside_the_slice_leaves_no_label(sim: MRSimulator) -> None:
    n = oblique_needle()
    far = SlicePose.from_normal((0.0, 0.0, 80.0), (0.0, 0.0, 1.0))
    res = sim.slice(far, n, params=QUIET)
    assert not res.artifact_mask.any()
    assert res.truth is not None and abs(res.truth.tip_offplane_mm) > 70


def test_volume_shows_the_needle_as_dark_voxels_along_its_axis() -> None:
    sim = MRSimulator(Phantom.breast(seed=0), seed=0)
    n = Needle(tip_patient=(10.0, -15.0, 5.0), direction_patient=(-1.0, 0.0, 0.0), gauge=14)
    vol = sim.volume(n, params=SequenceParams.truefisp_3d(noise_sigma=0.0))
    plain = sim.volume(None, params=SequenceParams.truefisp_3d(noise_sigma=0.0))
    inv = np.linalg.inv(vol.T_patient_voxel)
    for x in (40.0, 25.0):
        i, j, k = (round(float(c)) for c in (inv @ np.array([x, -15.0, 5.0, 1.0]))[:3])
        assert vol.array[k, j, i] < 0.3 * plain.array[k, j, i]
    # beyond the tip, far from the needle, nothing changed
    i, j, k = (round(float(c)) for c in (inv @ np.array([-30.0, -15.0, 5.0, 1.0]))[:3])
    assert vol.array[k, j, i] == pytest.approx(plain.array[k, j, i], rel=0.02)


def test_fiducial_sphere_centroid_in_the_volume_is_sub_voxel_accurate() -> None:
    sim = MRSimulator(Phantom.breast(seed=0), seed=0)
    centres = np.array([[100.3, -70.6, 10.2], [-95.1, -60.0, -20.7]])
    vol = sim.volume(fiducials_patient=centres, params=SequenceParams.truefisp_3d(noise_sigma=0.0))
    arr = vol.array
    inv = np.linalg.inv(vol.T_patient_voxel)
    for c in centres:
        i, j, k = (round(float(x)) for x in (inv @ np.r_[c, 1.0])[:3])
        box = arr[k - 5:k + 6, j - 5:j + 6, i - 5:i + 6].astype(float)
        w = np.clip(box - 0.5 * box.max(), 0, None)
        kk, jj, ii = np.meshgrid(np.arange(k - 5, k + 6), np.arange(j - 5, j + 6), np.arange(i - 5, i + 6),
                                 indexing="ij")
        cen_ijk = np.array([(w * ii).sum(), (w * jj).sum(), (w * kk).sum()]) / w.sum()
        cen = (vol.T_patient_voxel @ np.r_[cen_ijk, 1.0])[:3]
        assert np.linalg.norm(cen - c) < 0.4


def test_fiducial_appears_as_a_bright_disc_in_a_slice_through_it(sim: MRSimulator) -> None:
    c = np.array([100.0, -60.0, 12.0])
    pose = SlicePose.from_normal(c, (0.0, 0.0, 1.0), read_hint=(0.0, 1.0, 0.0))
    res = sim.slice(pose, None, fiducials_patient=[c], params=QUIET)
    T = res.T_patient_pixel
    u, v = np.linalg.solve(T, np.r_[c, 1.0])[:2]
    # markers sit in the air beside the breast: look in a window around the expected position
    iu, iv = round(float(u)), round(float(v))
    win = res.image[iv - 10:iv + 11, iu - 10:iu + 11]
    bright = win > 0.5 * float(win.max())
    assert float(win.max()) > 500.0  # as bright as fat, far above the air around it
    vs, us = np.nonzero(bright)
    assert math.hypot(us.mean() + iu - 10 - u, vs.mean() + iv - 10 - v) < 0.3
    # a 4 mm sphere cut through its centre by a 5 mm slab: a disc of roughly 3–4 mm radius
    radius_mm = math.sqrt(bright.sum() / math.pi) * 1.5
    assert 2.5 < radius_mm < 4.5
    assert res.truth is None and not res.artifact_mask.any()
