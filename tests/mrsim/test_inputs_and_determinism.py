"""Same seeds, same images; clear errors for input that makes no sense."""

from __future__ import annotations

import numpy as np
import pytest

from tracker_core.geometry import GeometryError, SlicePose
from tracker_core.mrsim import (
    Lesion,
    MRSimulator,
    Needle,
    NeedleError,
    Phantom,
    PhantomError,
    SequenceError,
    SequenceParams,
    SimulationError,
)

POSE = SlicePose.from_normal((10.0, -15.0, 5.0), (0.0, 0.0, 1.0), read_hint=(1.0, 0.0, 0.0))
NEEDLE = Needle(tip_patient=(10.0, -15.0, 5.0), direction_patient=(-1.0, 0.0, 0.2), gauge=14)


def test_same_seed_same_image_and_different_noise_seed_different_noise() -> None:
    a = MRSimulator(Phantom.breast(seed=4), seed=7).slice(POSE, NEEDLE, noise_seed=3)
    b = MRSimulator(Phantom.breast(seed=4), seed=7).slice(POSE, NEEDLE, noise_seed=3)
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.artifact_mask, b.artifact_mask)
    c = MRSimulator(Phantom.breast(seed=4), seed=7).slice(POSE, NEEDLE, noise_seed=4)
    assert not np.array_equal(a.image, c.image)
    np.testing.assert_array_equal(a.noise_free, c.noise_free)
    # without a noise seed, a fresh simulator reproduces the same sequence of frames
    s1, s2 = MRSimulator(Phantom.breast(seed=4), seed=7), MRSimulator(Phantom.breast(seed=4), seed=7)
    f1 = [s1.slice(POSE, NEEDLE).image for _ in range(2)]
    f2 = [s2.slice(POSE, NEEDLE).image for _ in range(2)]
    np.testing.assert_array_equal(f1[0], f2[0])
    np.testing.assert_array_equal(f1[1], f2[1])
    assert not np.array_equal(f1[0], f1[1])


def test_phantom_texture_depends_on_the_seed_only() -> None:
    pts = np.random.default_rng(0).uniform([-50, -40, -40], [50, 20, 40], (2000, 3))
    l0 = Phantom.breast(seed=0).tissue_at(pts)
    assert np.array_equal(l0, Phantom.breast(seed=0).tissue_at(pts))
    assert (l0 != Phantom.breast(seed=1).tissue_at(pts)).mean() > 0.05


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"TR_ms": 0.0}, "TR_ms"), ({"TR_ms": -3.0}, "TR_ms"), ({"flip_deg": 0.0}, "flip_deg"),
    ({"flip_deg": 190.0}, "flip_deg"), ({"TE_ms": 5.0}, "TE_ms"), ({"bandwidth_hz_per_px": 0.0}, "bandwidth"),
    ({"rf_bandwidth_hz": -1.0}, "rf_bandwidth"), ({"readout_sign": 2}, "readout_sign"),
    ({"noise_sigma": -1.0}, "noise_sigma"), ({"TR_ms": float("nan")}, "TR_ms"), ({"kind": "epi"}, "kind"),
])
def test_nonsense_sequence_parameters_are_refused_naming_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(SequenceError, match=field):
        SequenceParams.bssfp_2d(**kwargs)


def test_bad_needles_phantoms_and_simulators() -> None:
    with pytest.raises(NeedleError, match="gauge"):
        Needle(tip_patient=(0, 0, 0), direction_patient=(1, 0, 0), gauge=7)
    with pytest.raises(NeedleError, match="zero length"):
        Needle(tip_patient=(0, 0, 0), direction_patient=(0, 0, 0))
    with pytest.raises(NeedleError, match="length_mm"):
        Needle(tip_patient=(0, 0, 0), direction_patient=(1, 0, 0), length_mm=-5.0)
    with pytest.raises(NeedleError, match="tip_patient"):
        Needle(tip_patient=(0, float("nan"), 0), direction_patient=(1, 0, 0))
    with pytest.raises(PhantomError, match="outside the breast"):
        Phantom.breast(lesion=Lesion.box(center_patient=(0.0, -200.0, 0.0)))
    with pytest.raises(PhantomError, match="size_mm"):
        Lesion.box(center_patient=(0, 0, 0), size_mm=(1, -1, 1))
    ph = Phantom.breast(seed=0)
    with pytest.raises(SimulationError, match="field_strength_T"):
        MRSimulator(ph, field_strength_T=0.0)
    with pytest.raises(SimulationError, match="T_device_patient"):
        MRSimulator(ph, T_device_patient=np.diag([2.0, 1.0, 1.0, 1.0]))


def test_bad_slice_requests() -> None:
    sim = MRSimulator(Phantom.breast(seed=0))
    outside = Needle(tip_patient=(0.0, 0.0, 150.0), direction_patient=(0.0, 0.0, 1.0))
    with pytest.raises(SimulationError, match="outside the field of view"):
        sim.slice(POSE, outside)
    with pytest.raises(SimulationError, match="outside the field of view"):
        sim.volume(outside)
    with pytest.raises(SimulationError, match="SlicePose"):
        sim.slice(np.eye(4), NEEDLE)  # type: ignore[arg-type]
    with pytest.raises(GeometryError, match="not orthogonal"):
        SlicePose.from_vectors((0, 0, 0), (0, 0, 1), (1, 0, 0), (0.6, 0.8, 0.0))
    with pytest.raises(SimulationError, match="thickness_mm"):
        sim.slice(POSE, NEEDLE, thickness_mm=0.0)
    with pytest.raises(SimulationError, match="spacing"):
        sim.slice(POSE, NEEDLE, spacing=(1.5, -1.0))
    with pytest.raises(SimulationError, match="shape"):
        sim.slice(POSE, NEEDLE, shape=(0, 192))
    with pytest.raises(SimulationError, match="fiducials_patient"):
        sim.slice(POSE, NEEDLE, fiducials_patient=np.zeros((2, 2)))
    with pytest.raises(SimulationError, match="noise_seed"):
        sim.slice(POSE, NEEDLE, noise_seed=-1)
