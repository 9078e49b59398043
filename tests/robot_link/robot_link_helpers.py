"""Helpers shared by the robot_link tests (a uniquely named module, importable from the test files)."""

from __future__ import annotations

import numpy as np

from robot_link import RobotClient, SimController
from tracker_core.geometry import invert_transform

#: Fast steppers so motions finish in a few ticks (the real rates are 8 / 30 Hz).
FAST_HZ = 4000.0



def registration_of(ctl: SimController) -> np.ndarray:
    """A perfect registration (T_robot_patient) from the simulator's placement."""
    return invert_transform(ctl.T_patient_robot_true)


def target_pose_patient(ctl: SimController, target_robot: list[float], direction_robot: list[float]) -> np.ndarray:
    """TGT_ body: origin = target, +z = needle direction, in patient mm."""
    d = np.asarray(direction_robot, float)
    d /= np.linalg.norm(d)
    x = np.cross([0.0, 1.0, 0.0], d)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(d, x), d, target_robot
    return ctl.T_patient_robot_true @ T


def drive_to(client: RobotClient, ctl: SimController, state: str) -> None:
    """Bring a fresh controller (in START_UP) to ``state`` through legal transitions."""
    if state == "START_UP":
        return
    if state in ("STOP", "EMERGENCY"):
        client.set_state(state)
        return
    if state == "MANUAL":
        client.set_state("MANUAL")
        return
    client.set_state("CALIBRATION")
    if state == "CALIBRATION":
        return
    client.send_registration(registration_of(ctl))
    client.set_state("PLANNING")
    if state == "PLANNING":
        return
    client.set_state("TARGETING")
    if state == "TARGETING":
        return
    client.send_target(target_pose_patient(ctl, [5.0, 3.0, 120.0], [0.1, 0.0, 1.0]))
    client.set_state("MOVE_TO_TARGET")
    assert state == "MOVE_TO_TARGET"
