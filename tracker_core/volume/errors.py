"""The one exception type of :mod:`tracker_core.volume`."""

from __future__ import annotations


class VolumeError(ValueError):
    """A volume (or the files it is read from) that cannot be used; the message names what and where."""
