"""3D volumes with geometry, DICOM series I/O and reslicing."""

from .core import Volume
from .dicom_io import read_dicom_series, write_dicom_series
from .errors import VolumeError
from .reslice import reslice, sample, sample_voxel, slab_offsets

__all__ = ["Volume", "VolumeError", "read_dicom_series", "reslice", "sample", "sample_voxel", "slab_offsets",
           "write_dicom_series"]
