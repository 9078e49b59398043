"""Exception tree of the fluoroscopy registration package."""

from __future__ import annotations


class FluoroError(ValueError):
    """Base class: bad input or a failed step of two-view fluoroscopy registration / planning."""


class CArmGeometryError(FluoroError):
    """A C-arm image whose DICOM geometry is missing, malformed or unusable (names file, tag, value)."""


class RegistrationError(FluoroError):
    """The end-effector could not be registered (too few spheres, no consistent match, single image)."""


class PlanningError(FluoroError):
    """A plan that cannot be built from the marks given (rays that do not meet, points behind the source)."""
