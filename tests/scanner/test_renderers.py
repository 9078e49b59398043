"""The rendering seam: the static-volume renderer draws the volume and the world's needle where they are."""

from __future__ import annotations

import numpy as np

from tracker_core.geometry import SlicePose
from tracker_core.scanner.sim_render import (
    NeedleState,
    SliceRenderer,
    StaticWorld,
    VolumeResliceRenderer,
    WorldSource,
    ellipsoid_phantom,
)


def test_reslice_renderer_reproduces_a_volume_slice_and_draws_the_needle() -> None:
    vol = ellipsoid_phantom((16, 32, 32), 3.0)
    world = StaticWorld()
    r = VolumeResliceRenderer(vol, world)
    assert isinstance(r, SliceRenderer) and isinstance(world, WorldSource)
    k = 8
    centre = vol.T_patient_voxel @ np.array([15.5, 15.5, k, 1.0])
    pose = SlicePose.from_vectors(centre[:3], [0, 0, 1], [1, 0, 0], [0, 1, 0])
    img, truth = r.render_slice(pose, (32, 32), (3.0, 3.0), 0.0)
    assert np.allclose(img, vol.array[k], atol=1e-5) and truth["needle"] is None
    # a needle lying in the slice along +x through the centre
    world.set_needle(NeedleState(tip_patient=centre[:3], direction_patient=np.array([1.0, 0.0, 0.0]), length_mm=30))
    img2, truth2 = r.render_slice(pose, (32, 32), (3.0, 3.0), 0.0)
    assert truth2["needle_in_slice"]
    row = 15  # v along +y: the needle's row; columns left of the tip (u < 15.5) are the shaft
    assert np.all(img2[row, 7:15] < 0.1 * vol.array[k, row, 7:15] + 1e-6)
    assert np.allclose(img2[row, 20:], vol.array[k, row, 20:])  # beyond the tip: untouched
