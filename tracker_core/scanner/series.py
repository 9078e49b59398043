"""Assembling a 3D series (one frame per slice, ``dimension: "3D"``) into a ``Volume``.

Slices are ordered by projecting each frame's first-pixel position on the normal (DESIGN.md: never by
SliceLocation); the slice step is checked to be uniform and along the normal.
"""

from __future__ import annotations

import logging

import numpy as np

from tracker_core.geometry import FloatArray
from tracker_core.volume import Volume

from .errors import ScannerProtocolError
from .frames import ScannerFrame

log = logging.getLogger(__name__)

#: Largest deviation (mm) of a slice from the uniform grid the series defines.
SLICE_GRID_TOL_MM = 1e-3 * 50


class VolumeAssembler:
    """Collects the frames of 3D series; ``add`` returns the ``Volume`` when a series is complete."""

    def __init__(self) -> None:
        self._series: dict[str, dict[int, ScannerFrame]] = {}

    def add(self, frame: ScannerFrame) -> Volume | None:
        if frame.dimension != "3D":
            return None
        if frame.number_of_slices is None:
            raise ScannerProtocolError(f"3D frame {frame.instance_number} has no acquisition.numberOfSlices")
        n = frame.number_of_slices
        if not 0 <= frame.slice_index < n:
            raise ScannerProtocolError(f"3D frame sliceIndex {frame.slice_index} is outside 0..{n - 1}")
        key = frame.series_uuid or "<no series>"
        got = self._series.setdefault(key, {})
        got[frame.slice_index] = frame
        if len(got) < n:
            return None
        del self._series[key]
        return assemble_volume(list(got.values()))

    def pending(self) -> dict[str, int]:
        """series UUID → slices received so far."""
        return {k: len(v) for k, v in self._series.items()}


def assemble_volume(frames: list[ScannerFrame]) -> Volume:
    """A ``Volume`` (float32 physical values) from the frames of one series; checks a consistent grid."""
    if not frames:
        raise ScannerProtocolError("no frames to assemble into a volume")
    f0 = frames[0]
    T0 = f0.T_patient_pixel
    for f in frames[1:]:
        if f.shape != f0.shape or not np.allclose(f.spacing_mm, f0.spacing_mm):
            raise ScannerProtocolError(f"series slices differ in size or spacing ({f.shape} vs {f0.shape})")
        if not np.allclose(f.T_patient_pixel[:3, :3], T0[:3, :3], atol=1e-6):
            raise ScannerProtocolError("series slices differ in orientation")
    normal = T0[:3, 2]
    order = sorted(frames, key=lambda f: float(f.T_patient_pixel[:3, 3] @ normal))
    origins = np.array([f.T_patient_pixel[:3, 3] for f in order])
    if len(order) > 1:
        step: FloatArray = (origins[-1] - origins[0]) / (len(order) - 1)
    else:
        step = normal * max(f0.thickness_mm, 1.0)
    expected = origins[0] + np.arange(len(order))[:, None] * step[None, :]
    dev = float(np.max(np.linalg.norm(origins - expected, axis=1)))
    if dev > SLICE_GRID_TOL_MM:
        raise ScannerProtocolError(f"series slices are not on a uniform grid (deviation {dev:.4f} mm)")
    if float(np.linalg.norm(np.cross(step, normal))) > 1e-3 * max(1.0, float(np.linalg.norm(step))):
        log.warning("series slice step %s is not along the slice normal (sheared volume)", step)
    T = np.eye(4)
    T[:3, 0] = T0[:3, 0]
    T[:3, 1] = T0[:3, 1]
    T[:3, 2] = step
    T[:3, 3] = origins[0]
    return Volume(np.stack([f.image for f in order]).astype(np.float32), T)
