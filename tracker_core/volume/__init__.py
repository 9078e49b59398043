"""3D volumes with geometry, DICOM series I/O and reslicing."""

from .core import Volume, VolumeError

__all__ = ["Volume", "VolumeError"]
