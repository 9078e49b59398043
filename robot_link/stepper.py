"""Pneumatic stepper joints as the simulated controller drives them: believed count vs real rack position.

Each joint steps toward its whole-step set-point at a bounded rate (loaded or unloaded). The controller
counts steps (``believed``, no encoders); the rack (``real``) follows each step unless the step is lost:
an injected skip, a random loss whose probability rises as the supply pressure falls
(:meth:`StepperSpec.skip_probability`), or a pressure drop below ``rack_hold_min_kPa`` that disengages
the rack — it stays put while the count runs on and re-engages a whole number of tooth pitches
(``2 × cylinders`` steps) behind. The rack never leaves the joint's range: a step against its end stop is
lost (the count runs on), as on the mechanism. Not thread-safe by itself: the controller calls it under its lock.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from .model_config import JointSpec, StepperSpec


@dataclass
class _Joint:
    spec: JointSpec
    rate_hz: float
    believed: int = 0
    real: int = 0
    setpoint: int = 0
    pending_skips: int = 0
    accumulator: float = 0.0
    #: While the rack is disengaged: the count when it let go.
    frozen_from: int | None = None
    lost_steps: int = 0


@dataclass
class PressureDrop:
    supply_kPa: float
    until_s: float
    joints: tuple[int, ...]


@dataclass
class StepperBank:
    """All joints of one robot, advanced by :meth:`tick`."""

    joints_spec: tuple[JointSpec, ...]
    stepper: StepperSpec
    step_rate_loaded_hz: float
    step_rate_unloaded_hz: float
    skip_prob_at_nominal: float | None = None
    seed: int = 0
    joints: list[_Joint] = field(init=False)
    drop: PressureDrop | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        if self.step_rate_loaded_hz <= 0 or self.step_rate_unloaded_hz <= 0:
            raise ValueError(
                f"step rates must be > 0, got loaded {self.step_rate_loaded_hz}, unloaded {self.step_rate_unloaded_hz}"
            )
        self.joints = [
            _Joint(s, self.step_rate_loaded_hz if s.loaded else self.step_rate_unloaded_hz) for s in self.joints_spec
        ]
        self._rng = np.random.default_rng(self.seed)

    # ----- queries --------------------------------------------------------------------------------
    @property
    def believed(self) -> list[int]:
        return [j.believed for j in self.joints]

    @property
    def real(self) -> list[int]:
        return [j.real for j in self.joints]

    @property
    def setpoints(self) -> list[int]:
        return [j.setpoint for j in self.joints]

    @property
    def moving(self) -> bool:
        return any(j.believed != j.setpoint for j in self.joints)

    def supply_kPa(self, now_s: float) -> float:
        if self.drop is not None and now_s < self.drop.until_s:
            return self.drop.supply_kPa
        return self.stepper.supply_nominal_kPa

    def skip_probability(self, supply_kPa: float) -> float:
        p = self.stepper.skip_probability(supply_kPa)
        if self.skip_prob_at_nominal is not None and supply_kPa >= self.stepper.supply_nominal_kPa:
            p = self.skip_prob_at_nominal
        return p

    # ----- commands -------------------------------------------------------------------------------
    def set_setpoints(self, steps: ArrayLike) -> None:
        s = [int(v) for v in np.asarray(steps).reshape(-1)]
        if len(s) != len(self.joints):
            raise ValueError(f"expected {len(self.joints)} set-points, got {len(s)}")
        for j, v in zip(self.joints, s, strict=True):
            j.setpoint = v

    def stop(self) -> None:
        """Halt at once: the set-point becomes the current count."""
        for j in self.joints:
            j.setpoint = j.believed
            j.accumulator = 0.0

    def rereference(self, steps: ArrayLike) -> None:
        """Take ``steps`` as the true current position (the count changes, the rack does not move)."""
        s = [int(v) for v in np.asarray(steps).reshape(-1)]
        if len(s) != len(self.joints):
            raise ValueError(f"expected {len(self.joints)} positions, got {len(s)}")
        for j, v in zip(self.joints, s, strict=True):
            j.believed = v
            j.setpoint = v
            j.accumulator = 0.0
            if j.frozen_from is not None:
                j.frozen_from = v

    def inject_skip(self, joint: int, steps: int) -> None:
        """The next ``steps`` commanded steps of ``joint`` are lost."""
        self.joints[joint].pending_skips += int(steps)

    def pressure_drop(
        self, supply_kPa: float, duration_s: float, now_s: float, joints: ArrayLike | None = None
    ) -> None:
        """Supply falls to ``supply_kPa`` for ``duration_s``; below ``rack_hold_min_kPa`` the racks disengage."""
        js = tuple(range(len(self.joints))) if joints is None else tuple(int(v) for v in np.asarray(joints).ravel())
        self._end_drop()
        self.drop = PressureDrop(float(supply_kPa), now_s + float(duration_s), js)
        if supply_kPa < self.stepper.rack_hold_min_kPa:
            for i in js:
                self.joints[i].frozen_from = self.joints[i].believed

    def _end_drop(self) -> None:
        for j in self.joints:
            if j.frozen_from is not None:
                # The count ran on by `moved` while the rack stood still; it re-engages where the
                # phase fits, i.e. a whole number of tooth pitches behind the count.
                moved = j.believed - j.frozen_from
                pitch = j.spec.pitch_steps
                behind = pitch * int(np.round(moved / pitch))
                j.real += moved - behind
                j.lost_steps += abs(behind)
                j.frozen_from = None
        self.drop = None

    # ----- time -----------------------------------------------------------------------------------
    def tick(self, dt_s: float, now_s: float) -> bool:
        """Advance the motion by ``dt_s``; returns whether any joint stepped."""
        if self.drop is not None and now_s >= self.drop.until_s:
            self._end_drop()
        supply = self.supply_kPa(now_s)
        p_skip = self.skip_probability(supply)
        stepped = False
        for i, j in enumerate(self.joints):
            if j.believed == j.setpoint:
                j.accumulator = 0.0
                continue
            j.accumulator += j.rate_hz * dt_s
            n = int(j.accumulator + 1e-9)  # float sums of rate·dt must not lose a whole step
            j.accumulator -= n
            affected = self.drop is not None and i in self.drop.joints
            for _ in range(n):
                if j.believed == j.setpoint:
                    break
                d = 1 if j.setpoint > j.believed else -1
                j.believed += d
                stepped = True
                if j.frozen_from is not None:
                    continue  # rack disengaged: it stays put
                if j.pending_skips > 0:
                    j.pending_skips -= 1
                    j.lost_steps += 1
                    continue
                p = p_skip if (affected or self.drop is None) else self.skip_probability(
                    self.stepper.supply_nominal_kPa)
                if p > 0.0 and self._rng.random() < p:
                    j.lost_steps += 1
                    continue
                if not j.spec.min_steps <= j.real + d <= j.spec.max_steps:
                    # The rack is at its mechanical end stop (counts re-referenced too far, or steps lost the
                    # other way): the piston fires, the rack cannot move, the count runs on.
                    j.lost_steps += 1
                    continue
                j.real += d
        return stepped
