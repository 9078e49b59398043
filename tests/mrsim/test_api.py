"""The public API others build on: shapes, types, frames of a slice and the volume."""

from __future__ import annotations

import numpy as np
import pytest

from tracker_core.geometry import SlicePose
from tracker_core.mrsim import (
    Lesion,
    MRSimulator,
    Needle,
    NeedleTruth,
    Phantom,
    SequenceParams,
    SliceResult,
    needle_gauge_diameter_mm,
)
from tracker_core.mrsim.tissues import Tissue
from tracker_core.volume import Volume


@pytest.fixture(scope="module")
def sim() -> MRSimulator:
    return MRSimulator(Phantom.breast(seed=0), field_strength_T=1.5, seed=0)


def lateral_needle(tip=(10.0, -15.0, 5.0), gauge: int = 14) -> Needle:
    return Needle(tip_patient=tip, direction_patient=(-1.0, 0.0, 0.0), length_mm=150.0, gauge=gauge)


def test_gauge_table() -> None:
    assert needle_gauge_diameter_mm(14) == pytest.approx(2.11)
    assert needle_gauge_diameter_mm(18) == pytest.approx(1.27)
    with pytest.raises(ValueError, match="gauge 8G"):
        needle_gauge_diameter_mm(8)


def test_phantom_layout_and_lesion() -> None:
    ph = Phantom.breast(seed=3, lesion=Lesion.sphere(center_patient=(0.0, -20.0, 0.0), diameter_mm=12.0))
    assert ph.tissue_at(np.array([[0.0, -20.0, 0.0]]))[0] == Tissue.LESION
    assert ph.tissue_at(np.array([[0.0, -20.0, 7.0]]))[0] != Tissue.LESION
    assert not ph.contains(np.array([[0.0, -120.0, 0.0]]))[0]  # air in front of the nipple
    assert ph.tissue_at(np.array([[0.0, 50.0, 0.0]]))[0] == Tissue.MUSCLE
    default = Phantom.breast(seed=0)
    assert default.lesion is not None and default.lesion.kind == "box"
    np.testing.assert_allclose(default.lesion.size_mm, [23.0, 14.0, 7.0])
    lo, hi = default.fov
    np.testing.assert_allclose(hi - lo, [288.0, 288.0, 192.0])


def test_slice_result_contract(sim: MRSimulator) -> None:
    needle = lateral_needle()
    pose = SlicePose.from_normal((10.0, -15.0, 5.0), (0.0, 0.0, 1.0), read_hint=(1.0, 0.0, 0.0))
    res = sim.slice(pose, needle, noise_seed=1)
    assert isinstance(res, SliceResult)
    assert res.image.shape == (192, 192) and res.image.dtype == np.float32
    assert res.artifact_mask.shape == (192, 192) and res.artifact_mask.dtype == bool
    np.testing.assert_allclose(res.T_patient_pixel, pose.T_patient_pixel((192, 192), (1.5, 1.5)))
    assert isinstance(res.truth, NeedleTruth)
    assert res.params == SequenceParams.bssfp_2d()
    np.testing.assert_allclose(res.truth.tip_patient, [10.0, -15.0, 5.0])
    assert res.truth.inserted
    # the tip pixel maps back to the tip through T_patient_pixel
    u, v = res.truth.tip_pixel
    p = res.T_patient_pixel @ np.array([u, v, res.truth.tip_offplane_mm, 1.0])
    np.testing.assert_allclose(p[:3], [10.0, -15.0, 5.0], atol=1e-9)
    assert 50 < float(np.median(res.image[res.image > 50])) < 1000


def test_volume_contract(sim: MRSimulator) -> None:
    vol = sim.volume(fiducials_patient=np.array([[100.0, -60.0, 0.0]]), noise_seed=0)
    assert isinstance(vol, Volume)
    assert vol.array.shape == (128, 192, 192) and vol.array.dtype == np.float32
    np.testing.assert_allclose(vol.spacing, [1.5, 1.5, 1.5])
    assert vol.orientation == "LPS"
    # the fiducial is bright at its centre voxel
    ijk = np.linalg.solve(vol.T_patient_voxel, np.array([100.0, -60.0, 0.0, 1.0]))[:3]
    i, j, k = (round(float(x)) for x in ijk)
    assert vol.array[k, j, i] > 3 * float(np.median(vol.array[vol.array > 30]))
