"""Physics of the needle artifact: field symmetries, θ dependence, dipole check, bSSFP bands, sizes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tracker_core.geometry import SlicePose
from tracker_core.mrsim import (
    DELTA_CHI_TITANIUM,
    MRSimulator,
    Needle,
    Phantom,
    SequenceParams,
    bssfp_signal,
    dipole_field,
    infinite_cylinder_field,
    needle_mask,
)

B0_HFS = np.array([0.0, 0.0, -1.0])  # device +z in patient LPS for head-first supine


def needle_at_angle(theta_deg: float, gauge: int = 14, tip_mm: float = 60.0) -> Needle:
    """A needle through the patient origin at θ to B0 (in the x–z plane); the tip is ``tip_mm`` past it."""
    t = math.radians(theta_deg)
    d = np.array([-math.sin(t), 0.0, -math.cos(t)])
    return Needle(tip_patient=tip_mm * d, direction_patient=d, gauge=gauge, length_mm=150.0)


def test_shaft_field_matches_the_textbook_cylinder_and_has_cos2phi_symmetry() -> None:
    needle = needle_at_angle(90.0)
    a = needle.radius_mm
    d = needle.direction_patient
    e1 = B0_HFS - (B0_HFS @ d) * d
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    phis = np.linspace(0, 2 * math.pi, 24, endpoint=False)
    for r in (1.5 * a, 2 * a, 4 * a):
        pts = np.array([r * (math.cos(p) * e1 + math.sin(p) * e2) for p in phis])  # mid-shaft, 60 mm from tip
        f = needle.field_relative(pts, B0_HFS)
        ref = infinite_cylinder_field(r, phis, math.pi / 2, a)
        # the finite needle's tip, 60 mm away, adds a nearly uniform ~2e-3 of the lobe at 4 radii
        tol = 5e-3 * float(np.abs(ref).max())
        np.testing.assert_allclose(f, ref, rtol=2e-3, atol=tol)
        # cos 2φ: period π, sign flip at π/2, zero at π/4
        np.testing.assert_allclose(f, np.roll(f, 12), rtol=1e-4, atol=tol)
        np.testing.assert_allclose(f, -np.roll(f, 6), rtol=1e-4, atol=tol)
        assert abs(f[3]) < tol
    # peak at the surface, θ = 90°, 1.5 T: γ̄·B0·Δχ/2 ≈ 6.1 kHz
    peak_hz = 42.577e6 * 1.5 * float(needle.field_relative(a * e1[None, :] * 1.0001, B0_HFS)[0])
    assert peak_hz == pytest.approx(6.1e3, rel=0.02)


@pytest.mark.parametrize("theta", [0.0, 20.0, 45.0, 70.0])
def test_shaft_field_scales_with_sin2_theta_and_vanishes_parallel_to_b0(theta: float) -> None:
    n90, nt = needle_at_angle(90.0), needle_at_angle(theta)
    a = n90.radius_mm

    def lobe(n: Needle) -> float:
        d = n.direction_patient
        e1 = B0_HFS - (B0_HFS @ d) * d
        e1 = e1 / np.linalg.norm(e1) if np.linalg.norm(e1) > 1e-9 else np.array([1.0, 0.0, 0.0])
        return float(n.field_relative((2.0 * a * e1)[None, :], B0_HFS)[0])

    ratio = lobe(nt) / lobe(n90)
    assert ratio == pytest.approx(math.sin(math.radians(theta)) ** 2, abs=2e-3)


def test_dipole_convolution_agrees_with_closed_form_shaft_within_10_percent() -> None:
    vox, a, n = 0.1, 1.0, 192
    c = (n - 1) / 2
    kk, jj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    r = np.hypot((kk - c) * vox, (jj - c) * vox)
    occ = 1.0 / (1.0 + np.exp(-2.0 * 20.0 * (a - r)))
    mask = np.repeat(occ[:, :, None], 2, axis=2)  # cylinder along i, periodic there (infinite)
    for theta in (90.0, 45.0):
        th = math.radians(theta)
        f = dipole_field(mask, vox, (math.cos(th), 0.0, math.sin(th)), pad_factor=(1, 2, 2))
        for rr in (1.5, 2.0, 2.5, 3.0):
            k = round(c + rr * a / vox)
            rad = (k - c) * vox
            ref = float(infinite_cylinder_field(rad, 0.0, th, a))
            assert float(f[k, int(c), 0]) == pytest.approx(ref, rel=0.10)
            # and 90° around the axis the lobe is negative
            j = round(c + rr * a / vox)
            assert float(f[int(c), j, 0]) == pytest.approx(-ref, rel=0.10)
        # inside: (Δχ/6)(3cos²θ − 1)
        assert float(f[int(c), int(c), 0]) == pytest.approx(DELTA_CHI_TITANIUM / 6 * (3 * math.cos(th) ** 2 - 1),
                                                             rel=0.1, abs=2e-6)


@pytest.mark.slow
def test_dipole_convolution_of_a_finite_rod_matches_closed_form_shaft_and_axis_tip() -> None:
    vox, n, a = 0.25, 96, 1.055
    tip_idx = np.array([47.5, 47.5, 60.0])
    m = needle_mask((n, n, n), vox, a, tip_index_ijk=tip_idx, axis_ijk=(0, 0, 1))
    tip_mm = tip_idx * vox
    rod = Needle(tip_patient=tip_mm, direction_patient=(0, 0, 1), length_mm=tip_mm[2] + 0.5 * vox, diameter_mm=2 * a)
    from scipy import ndimage

    for theta in (90.0, 45.0, 0.0):
        th = math.radians(theta)
        b = np.array([math.sin(th), 0.0, math.cos(th)])
        f = dipole_field(m, vox, b)
        pts = [tip_mm + np.array([rr * a, 0.0, -6.0]) for rr in (1.5, 2.0, 3.0)]
        if theta == 0.0:
            pts += [tip_mm + np.array([0.0, 0.0, rr * a]) for rr in (1.5, 2.0, 3.0)]
        for p in pts:
            idx = p / vox
            fv = float(ndimage.map_coordinates(f, [[idx[2]], [idx[1]], [idx[0]]], order=1)[0])
            cf = float(rod.field_relative(p[None, :], b)[0])
            assert cf == pytest.approx(fv, rel=0.10, abs=2e-3 * DELTA_CHI_TITANIUM)


def test_bssfp_dark_bands_sit_at_half_integer_multiples_of_one_over_tr() -> None:
    for TR in (3.0, 4.0, 5.5):
        df = np.linspace(-1.6e3 / TR, 1.6e3 / TR, 32001)
        s = np.abs(bssfp_signal(1270.0, 57.0, math.radians(40), TR, TR / 2, df))
        interior = (s[1:-1] < s[:-2]) & (s[1:-1] < s[2:]) & (s[1:-1] < 0.2 * s.max())
        minima = df[1:-1][interior]
        expected = np.array([(k + 0.5) * 1e3 / TR for k in range(-2, 1)])
        expected = np.concatenate([expected, -expected[::-1]])
        expected = np.unique(expected[np.abs(expected) < 1.6e3 / TR])
        assert minima.size == expected.size
        np.testing.assert_allclose(np.sort(minima), expected, atol=0.2)
        # on resonance is a maximum region, not a band, with the default Δθ = π
        assert s[df.size // 2] > 5 * s[interior.nonzero()[0][0] + 1]
    # without the alternating RF the null moves to resonance
    s0 = np.abs(bssfp_signal(1270.0, 57.0, math.radians(40), 4.0, 2.0, np.array([0.0, 125.0]), phase_cycle_rad=0.0))
    assert s0[0] < 0.1 * s0[1]


def artifact_diameter_mm(gauge: int, theta: float, b0: float) -> float:
    """Equivalent diameter of the < 50 % region in a cross-section (physics.md's 2D check settings)."""
    sim = MRSimulator(Phantom.uniform(), field_strength_T=b0, b0_inhomogeneity_hz=0.0, coil_shading=False)
    prm = SequenceParams.bssfp_2d(TR_ms=4.0, TE_ms=2.0, flip_deg=60.0, bandwidth_hz_per_px=1000.0, noise_sigma=0.0)
    n = needle_at_angle(theta, gauge)
    pose = SlicePose.from_normal((0.0, 0.0, 0.0), n.direction_patient, read_hint=(0.0, 1.0, 0.0))
    res = sim.slice(pose, n, params=prm, shape=(64, 64), spacing=(1.0, 1.0))
    return 2.0 * math.sqrt(float(res.artifact_mask.sum()) / math.pi)


#: physics.md, 1.5 T, bSSFP TR 4 ms, α 60°, 1 mm pixels: diameter of the < 50 % region (mm)
PHYSICS_TABLE = {(14, 90.0): 12.6, (14, 45.0): 8.6, (14, 20.0): 5.0, (18, 90.0): 7.8, (18, 45.0): 5.3, (18, 20.0): 3.9}


def test_artifact_size_follows_the_physics_table_gauge_angle_and_field() -> None:
    sizes = {(g, t, b): artifact_diameter_mm(g, t, b) for g in (14, 18) for t in (90.0, 45.0, 20.0) for b in (1.5, 3.0)}
    for (g, t), ref in PHYSICS_TABLE.items():
        assert sizes[(g, t, 1.5)] == pytest.approx(ref, rel=0.3), (g, t)
    for b in (1.5, 3.0):
        for t in (90.0, 45.0, 20.0):
            assert sizes[(14, t, b)] > sizes[(18, t, b)]
        assert sizes[(14, 90.0, b)] > sizes[(14, 45.0, b)] > sizes[(14, 20.0, b)]
    for g in (14, 18):
        for t in (90.0, 45.0):
            assert sizes[(g, t, 3.0)] > sizes[(g, t, 1.5)]


def test_no_shaft_artifact_parallel_to_b0() -> None:
    parallel = artifact_diameter_mm(14, 0.0, 1.5)
    # only the metal itself (2.1 mm) can darken pixels; at 90° the void is ~12 mm
    assert parallel <= 2.6
    assert artifact_diameter_mm(14, 90.0, 1.5) > 4 * max(parallel, 1.0)


def test_cross_section_is_a_symmetric_cloverleaf_without_readout_shift() -> None:
    sim = MRSimulator(Phantom.uniform(), b0_inhomogeneity_hz=0.0, coil_shading=False)
    prm = SequenceParams.bssfp_2d(bandwidth_hz_per_px=1e7, rf_bandwidth_hz=1e7, noise_sigma=0.0)
    n = needle_at_angle(90.0)
    # normal along the needle; read along patient y, phase along B0's projection (z)
    pose = SlicePose.from_normal((0.0, 0.0, 0.0), n.direction_patient, read_hint=(0.0, 1.0, 0.0))
    res = sim.slice(pose, n, params=prm, shape=(65, 65), spacing=(1.0, 1.0))
    img = res.noise_free.astype(np.float64)
    c = 32
    crop = img[c - 12:c + 13, c - 12:c + 13]
    np.testing.assert_allclose(crop, crop[::-1, :], rtol=0.03, atol=2.0)
    np.testing.assert_allclose(crop, crop[:, ::-1], rtol=0.03, atol=2.0)
    # four lobes along B0's projection (u = ±z) and across it (v), none on the diagonals where cos 2φ = 0
    rel = img / float(np.median(img))
    for k in (3, 4, 6, 7):
        assert rel[c, c + k] < 0.7 and rel[c + k, c] < 0.7 and rel[c - k, c] < 0.7
    for k in (3, 4, 6, 7):
        assert rel[c + k, c + k] > 0.9 and rel[c - k, c + k] > 0.9


def test_readout_displacement_makes_the_artifact_asymmetric_and_flips_with_the_readout_sign() -> None:
    sim = MRSimulator(Phantom.uniform(), b0_inhomogeneity_hz=0.0, coil_shading=False)
    n = needle_at_angle(90.0)
    pose = SlicePose.from_normal((0.0, 0.0, 0.0), n.direction_patient, read_hint=(0.0, 0.0, 1.0))
    imgs = []
    for sign in (1, -1):
        prm = SequenceParams.bssfp_2d(bandwidth_hz_per_px=250.0, readout_sign=sign, noise_sigma=0.0)
        imgs.append(sim.slice(pose, n, params=prm, shape=(65, 65), spacing=(1.0, 1.0)).noise_free.astype(float))
    a, b = imgs
    crop = slice(20, 45)
    assert np.abs(a[crop, crop] - a[crop, crop][::-1, :]).mean() > 5.0  # not symmetric along read (rows)
    np.testing.assert_allclose(a[crop, crop], b[crop, crop][::-1, :], rtol=0.05, atol=3.0)
    assert a.max() > 1.3 * float(np.median(a))  # pile-up brighter than the background


@pytest.mark.slow
@pytest.mark.parametrize("tip", ["flat", "conical"])
def test_dipole_tip_model_matches_an_independent_convolution_near_the_tip(tip: str) -> None:
    """Closed form + tip correction (0.2 mm basis) vs a full convolution on another grid (0.25 mm)."""
    from scipy import ndimage

    vox, n, a = 0.25, 96, 1.055
    tip_idx = np.array([47.5, 47.5, 64.0])
    m = needle_mask((n, n, n), vox, a, tip_index_ijk=tip_idx, axis_ijk=(0, 0, 1), tip=tip)  # type: ignore[arg-type]
    tip_mm = tip_idx * vox
    length = tip_mm[2] + 0.5 * vox
    plain = Needle(tip_mm, (0, 0, 1), length_mm=length, diameter_mm=2 * a)
    shaped = Needle(tip_mm, (0, 0, 1), length_mm=length, diameter_mm=2 * a, tip_shape=tip, tip_model="dipole")
    b = np.array([math.sin(math.radians(45)), 0.0, math.cos(math.radians(45))])
    f = dipole_field(m, vox, b)
    err_plain, err_dipole = [], []
    for rr in (1.5, 2.0, 3.0):
        for dv in ((0, 0, 1), (1, 0, 1), (1, 0, 0.3), (0, 1, 0.5)):
            p = tip_mm + rr * a * np.asarray(dv, float) / np.linalg.norm(dv)
            idx = p / vox
            ref = float(ndimage.map_coordinates(f, [[idx[2]], [idx[1]], [idx[0]]], order=1)[0])
            scale = max(abs(ref), 0.01 * DELTA_CHI_TITANIUM)
            err_plain.append(abs(float(plain.field_relative(p[None, :], b)[0]) - ref) / scale)
            err_dipole.append(abs(float(shaped.field_relative(p[None, :], b)[0]) - ref) / scale)
    assert max(err_dipole) < 0.10
    assert max(err_plain) > 2 * max(err_dipole)  # the correction is doing something


def test_shaped_tips_use_the_dipole_model_and_bad_tip_options_are_refused() -> None:
    from tracker_core.mrsim import NeedleError

    n = Needle((0, 0, 0), (0, 0, 1), tip_shape="bevel")
    assert n.tip_model == "dipole"
    with pytest.raises(NeedleError, match="tip_shape"):
        Needle((0, 0, 0), (0, 0, 1), tip_shape="round")
    with pytest.raises(NeedleError, match="tip_model"):
        Needle((0, 0, 0), (0, 0, 1), tip_model="fem")


def test_gre_void_grows_with_echo_time() -> None:
    """Spoiled GRE: intravoxel dephasing exp(i2πΔf·TE), so the void radius grows like TE^(1/3)."""
    sim = MRSimulator(Phantom.uniform(), b0_inhomogeneity_hz=0.0, coil_shading=False)
    n = needle_at_angle(90.0, gauge=18)
    pose = SlicePose.from_normal((0.0, 0.0, 0.0), n.direction_patient, read_hint=(0.0, 1.0, 0.0))
    sizes = []
    for te in (3.0, 12.0):
        prm = SequenceParams.gre_2d(TE_ms=te, TR_ms=20.0, bandwidth_hz_per_px=2000.0, noise_sigma=0.0)
        res = sim.slice(pose, n, params=prm, shape=(64, 64), spacing=(1.0, 1.0))
        sizes.append(2.0 * math.sqrt(float(res.artifact_mask.sum()) / math.pi))
    assert sizes[1] > 1.2 * sizes[0] > 0
    assert sizes[1] / sizes[0] == pytest.approx(4.0 ** (1 / 3), rel=0.35)
