"""The artifact-to-physical offset table: how far the physical needle ends lie from the segmented artifact.

The susceptibility artifact of a titanium needle does not end where the needle ends: its size depends on
the needle's angle θ to B0 and the readout shifts it along the readout direction (the sign of the readout
flips the shift). The table holds, per readout relation and θ (0..90°), the median offsets measured on
simulated slices (:func:`tracker_core.tracking.calibrate_tip_offset`), shipped in
``static/tracking/tip_offset.json``:

* ``tip_offset_mm``: physical tip − artifact tip, along the axis (entry → tip); positive = the physical
  tip lies beyond the artifact's end;
* ``entry_offset_mm``: physical entry − artifact entry, along the axis;
* ``lateral_offset_mm``: physical axis − artifact centre line, across the needle in the slice plane,
  signed along the readout's component perpendicular to the needle (only non-zero for ``across``).

Readout relations: ``along_tip`` (read ∥ needle, pointing toward the tip), ``along_entry`` (read ∥ needle,
toward the entry), ``across`` (phase ∥ needle, read across it).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray

from .needle_types import LocalizationError

Readout = Literal["along_tip", "along_entry", "across"]
READOUTS: tuple[Readout, ...] = ("along_tip", "along_entry", "across")
FORMAT = "needle-console/tip-offset"
FORMAT_VERSION = 1
COLUMNS = ("tip_offset_mm", "entry_offset_mm", "lateral_offset_mm")

#: The shipped table.
DEFAULT_TABLE_PATH = Path(__file__).resolve().parents[2] / "static" / "tracking" / "tip_offset.json"


class TipOffsetError(LocalizationError):
    """A tip-offset table that cannot be used (the message names the file and field)."""


def readout_relation(read_patient: ArrayLike, axis_patient: ArrayLike) -> Readout:
    """Classify a slice's readout direction against the needle axis (entry → tip)."""
    r = np.asarray(read_patient, dtype=np.float64).reshape(3)
    a = np.asarray(axis_patient, dtype=np.float64).reshape(3)
    r = r / np.linalg.norm(r)
    a = a / np.linalg.norm(a)
    c = float(r @ a)
    if abs(c) >= np.cos(np.radians(45.0)):
        return "along_tip" if c > 0 else "along_entry"
    return "across"


def angle_to_b0_deg(axis_patient: ArrayLike, b0_patient: ArrayLike) -> float:
    """Angle between the needle *line* and B0, 0..90° (the artifact depends on the line, not its sign)."""
    a = np.asarray(axis_patient, dtype=np.float64).reshape(3)
    b = np.asarray(b0_patient, dtype=np.float64).reshape(3)
    c = abs(float(a @ b)) / (float(np.linalg.norm(a)) * float(np.linalg.norm(b)))
    return float(np.degrees(np.arccos(min(1.0, c))))


@dataclass(frozen=True)
class TipOffsetTable:
    """Offsets (mm) per readout relation, tabulated at ``angles_deg`` and interpolated linearly in θ."""

    angles_deg: FloatArray
    """Increasing angles to B0 (degrees, within 0..90)."""
    columns: Mapping[str, Mapping[str, FloatArray]]
    """``columns[readout][column]`` → values at ``angles_deg``; readouts in :data:`READOUTS`."""
    meta: Mapping[str, Any] = field(default_factory=dict)
    """Provenance: field strength, sequence, sample counts, spreads, the command that made it."""

    def __post_init__(self) -> None:
        ang = np.asarray(self.angles_deg, dtype=np.float64).reshape(-1)
        if ang.size < 1 or not np.all(np.isfinite(ang)) or np.any(np.diff(ang) <= 0):
            raise TipOffsetError(f"angles_deg must be finite and strictly increasing, got {ang.tolist()}")
        if ang[0] < 0 or ang[-1] > 90:
            raise TipOffsetError(f"angles_deg must lie in 0..90, got {ang.tolist()}")
        object.__setattr__(self, "angles_deg", ang)
        cols: dict[str, dict[str, FloatArray]] = {}
        for ro in READOUTS:
            if ro not in self.columns:
                raise TipOffsetError(f"readout {ro!r} missing (need {list(READOUTS)})")
            cols[ro] = {}
            for col in COLUMNS:
                v = np.asarray(self.columns[ro].get(col, np.zeros(ang.size)), dtype=np.float64).reshape(-1)
                if v.shape != ang.shape or not np.all(np.isfinite(v)):
                    raise TipOffsetError(f"{ro}.{col}: need {ang.size} finite values, got {v.tolist()}")
                cols[ro][col] = v
        object.__setattr__(self, "columns", cols)

    @classmethod
    def zero(cls) -> TipOffsetTable:
        """No correction (the artifact ends are taken as the physical ends)."""
        z: dict[str, Mapping[str, FloatArray]] = {ro: {c: np.zeros(2) for c in COLUMNS} for ro in READOUTS}
        return cls(np.array([0.0, 90.0]), z, {"source": "zero table: no correction"})

    def lookup(self, angle_deg: float, readout: Readout) -> dict[str, float]:
        """The three offsets (mm) at ``angle_deg`` (clamped to the table's range) for ``readout``."""
        if readout not in READOUTS:
            raise TipOffsetError(f"unknown readout relation {readout!r} (one of {list(READOUTS)})")
        th = float(np.clip(angle_deg, self.angles_deg[0], self.angles_deg[-1]))
        return {c: float(np.interp(th, self.angles_deg, self.columns[readout][c])) for c in COLUMNS}

    # ------------------------------------------------------------------ JSON
    def to_json_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "angles_deg": self.angles_deg.tolist(),
            "readouts": {ro: {c: [round(float(x), 4) for x in self.columns[ro][c]] for c in COLUMNS}
                         for ro in READOUTS},
            "meta": dict(self.meta),
        }

    def save(self, path: str | Path) -> None:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(self.to_json_dict(), indent=2) + "\n")

    @classmethod
    def from_json_dict(cls, d: Mapping[str, Any], source: str = "<dict>") -> TipOffsetTable:
        if not isinstance(d, Mapping):
            raise TipOffsetError(f"{source}: expected a JSON object at the top level")
        if d.get("format") != FORMAT:
            raise TipOffsetError(f"{source}: 'format' must be {FORMAT!r}, got {d.get('format')!r}")
        if d.get("version") != FORMAT_VERSION:
            raise TipOffsetError(f"{source}: unsupported 'version' {d.get('version')!r} (need {FORMAT_VERSION})")
        ro = d.get("readouts")
        if not isinstance(ro, Mapping):
            raise TipOffsetError(f"{source}: 'readouts' must be an object keyed by {list(READOUTS)}")
        ang = d.get("angles_deg")
        if not isinstance(ang, Sequence):
            raise TipOffsetError(f"{source}: 'angles_deg' must be a list of numbers")
        try:
            return cls(np.asarray(ang, dtype=np.float64), {k: dict(v) for k, v in ro.items()},
                       dict(d.get("meta", {})))
        except TipOffsetError as e:
            raise TipOffsetError(f"{source}: {e}") from None
        except (TypeError, ValueError) as e:
            raise TipOffsetError(f"{source}: malformed table ({e})") from None

    @classmethod
    def load(cls, path: str | Path | None = None) -> TipOffsetTable:
        """Read a table (default: the shipped ``static/tracking/tip_offset.json``)."""
        p = Path(path) if path is not None else DEFAULT_TABLE_PATH
        try:
            text = p.read_text()
        except OSError as e:
            raise TipOffsetError(f"{p}: cannot read tip-offset table ({e.strerror})") from None
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise TipOffsetError(f"{p}: not valid JSON ({e.msg} at line {e.lineno})") from None
        return cls.from_json_dict(d, str(p))


_DEFAULT: TipOffsetTable | None = None


def default_tip_offset_table() -> TipOffsetTable:
    """The shipped table, loaded once; the zero table if none has been shipped yet."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = TipOffsetTable.load() if DEFAULT_TABLE_PATH.exists() else TipOffsetTable.zero()
    return _DEFAULT
