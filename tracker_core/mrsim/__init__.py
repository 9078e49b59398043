"""Simulated MRI of a breast phantom with a titanium needle: physics-based susceptibility artifacts.

See docs/mrsim.md and /work/shared/physics.md. Public API::

    phantom = Phantom.breast(seed=0)                      # lesion: Lesion.box(...) / Lesion.sphere(...)
    needle = Needle(tip_patient=..., direction_patient=..., length_mm=150.0, gauge=14)
    sim = MRSimulator(phantom, field_strength_T=1.5)
    res = sim.slice(pose, needle)                         # SliceResult: image, truth, artifact_mask, ...
    vol = sim.volume(needle=None, fiducials_patient=...)  # tracker_core.volume.Volume
"""

from .constants import (
    DELTA_CHI_TITANIUM,
    GAMMA_BAR_HZ_PER_T,
    GAUGE_DIAMETER_MM,
    fat_shift_hz,
    needle_gauge_diameter_mm,
)
from .dipole import dipole_field, needle_mask
from .needle import Needle, NeedleError, infinite_cylinder_field, shaft_and_tip_field
from .phantom import Lesion, Phantom, PhantomError
from .sequences import SequenceError, SequenceParams, bssfp_signal, gre_signal
from .simulator import (
    ARTIFACT_FLOOR_FRACTION,
    ARTIFACT_FRACTION,
    FIDUCIAL_RADIUS_MM,
    MRSimulator,
    NeedleTruth,
    SimulationError,
    SliceResult,
    artifact_dark,
)
from .tip_field import TipBasis, tip_basis
from .tissues import Tissue

__all__ = [
    "ARTIFACT_FLOOR_FRACTION",
    "ARTIFACT_FRACTION",
    "DELTA_CHI_TITANIUM",
    "FIDUCIAL_RADIUS_MM",
    "GAMMA_BAR_HZ_PER_T",
    "GAUGE_DIAMETER_MM",
    "Lesion",
    "MRSimulator",
    "Needle",
    "NeedleError",
    "NeedleTruth",
    "Phantom",
    "PhantomError",
    "SequenceError",
    "SequenceParams",
    "SimulationError",
    "SliceResult",
    "TipBasis",
    "Tissue",
    "artifact_dark",
    "bssfp_signal",
    "dipole_field",
    "fat_shift_hz",
    "gre_signal",
    "infinite_cylinder_field",
    "needle_gauge_diameter_mm",
    "needle_mask",
    "shaft_and_tip_field",
    "tip_basis",
]
