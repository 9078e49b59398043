"""The simulated world's ground truth, shared by the simulated controller and the simulated scanner.

:class:`Truth` is what the controller's ``truth()`` snapshot (in process) and its ``TRUTH`` message (over
OpenIGTLink, after ``SIM_<id> {"truth": true}``) carry: the REAL joint positions and robot placement, so a
scanner simulator draws the real needle and fiducials, not the ones the controller believes in. All
poses and points are in patient LPS mm. Plain numpy; nothing here imports a simulator.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from tracker_core.geometry import FloatArray, check_transform


@dataclass(frozen=True)
class Truth:
    """Ground truth of the simulated robot at one instant."""

    q_real: tuple[int, ...]
    q_believed: tuple[int, ...]
    T_patient_robot: FloatArray
    #: Real needle-guide pose (origin at the guide tip, +z along the needle into the patient).
    T_patient_guide: FloatArray
    tip_patient_mm: FloatArray
    fiducials_patient_mm: FloatArray
    #: Unix time of the snapshot (s).
    t: float = 0.0

    def to_json(self) -> dict[str, Any]:
        """The ``TRUTH`` body of the contract (plus ``t``)."""
        return {
            "q_real": list(self.q_real),
            "q_believed": list(self.q_believed),
            "unit": "steps",
            "T_patient_robot": np.asarray(self.T_patient_robot).tolist(),
            "T_patient_guide": np.asarray(self.T_patient_guide).tolist(),
            "tip_patient_mm": np.asarray(self.tip_patient_mm).tolist(),
            "fiducials_patient_mm": np.asarray(self.fiducials_patient_mm).tolist(),
            "t": self.t,
        }

    @classmethod
    def from_json(cls, body: Mapping[str, Any]) -> Truth:
        """Parse and validate a ``TRUTH`` body; raises ValueError naming the bad field."""
        try:
            q_real = tuple(int(v) for v in body["q_real"])
            q_bel = tuple(int(v) for v in body["q_believed"])
            T_pr = check_transform(body["T_patient_robot"], "TRUTH.T_patient_robot", tol=1e-5)
            T_pg = check_transform(body["T_patient_guide"], "TRUTH.T_patient_guide", tol=1e-5)
            tip = np.asarray(body["tip_patient_mm"], dtype=np.float64).reshape(3)
            fid = np.asarray(body["fiducials_patient_mm"], dtype=np.float64).reshape(-1, 3)
        except KeyError as exc:
            raise ValueError(f"TRUTH: missing field {exc.args[0]!r}") from exc
        except (TypeError, ValueError) as exc:
            raise ValueError(f"TRUTH: bad value: {exc}") from exc
        return cls(q_real, q_bel, T_pr, T_pg, tip, fid, float(body.get("t", 0.0)))


def _as_truth(truth: Truth | Mapping[str, Any]) -> Truth:
    return truth if isinstance(truth, Truth) else Truth.from_json(truth)


def needle_from_truth(truth: Truth | Mapping[str, Any]) -> tuple[FloatArray, FloatArray]:
    """(real needle tip, unit needle direction), both in patient LPS mm, from a truth snapshot or body."""
    tr = _as_truth(truth)
    d = np.asarray(tr.T_patient_guide[:3, 2], dtype=np.float64)
    return np.asarray(tr.tip_patient_mm, dtype=np.float64).copy(), d / np.linalg.norm(d)


def needle_segment_from_truth(truth: Truth | Mapping[str, Any]) -> tuple[FloatArray, FloatArray]:
    """(guide tip, needle tip) in patient mm: the stretch of needle that is out of the guide."""
    tr = _as_truth(truth)
    return np.asarray(tr.T_patient_guide[:3, 3], dtype=np.float64).copy(), np.asarray(tr.tip_patient_mm).copy()
