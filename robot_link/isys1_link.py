"""Commanding the iSYS1-like robot over the robot link (contract /work/shared/robot-igtl.md).

The iSYS1-like robot speaks the same contract as the Sunram7-like one: ``static/robots/isys1_like.toml`` holds
both the closed-form model's numbers (:class:`robot_link.isys1.ISys1Config`) and the serial chain
``[X, Y, A, B, insertion]`` that :class:`robot_link.sim_controller.SimController` serves, so set-points are
whole steps and the same :class:`robot_link.client.RobotClient` drives it.

:func:`align_isys1` does what a console's "Align" does: ``CALIBRATION`` → ``CLB_`` (the two-view
registration, ``T_robot_patient``) → ``MANUAL`` → ``JOINTS_`` (the IK's steps) → wait until idle → read the
joint state the controller reports and map it back, by the model's forward kinematics, to the guide line in
patient mm. The controller's own ``CURRENT_POSITION`` (its FK of the same steps, in patient mm once
registered) is returned alongside so the two can be compared.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray, check_transform, invert_transform

from .client import RobotClient
from .isys1 import DEFAULT_CONFIG, ISys1Model, JointTarget, joints_from_steps, joints_setpoint_body
from .sim_controller import SimController, SimControllerConfig

#: The robot TOML the simulated iSYS1-like controller loads.
ISYS1_ROBOT_CONFIG = DEFAULT_CONFIG


@dataclass(frozen=True)
class AlignResult:
    """What the controller reports after an alignment."""

    setpoint_steps: tuple[int, ...]
    """Steps sent in ``JOINTS_`` ([X, Y, A, B, insertion])."""
    reported_steps: tuple[int, ...]
    """Steps in the last ``JOINT_STATE`` once idle (what the controller believes)."""
    q_reported: JointTarget
    T_patient_guide: FloatArray
    """Guide pose (tip origin, +z along the needle) from the model's FK of ``reported_steps``, patient mm."""
    T_patient_guide_controller: FloatArray | None
    """The controller's ``CURRENT_POSITION`` after alignment (patient mm), None if none arrived."""
    guide_line_patient: FloatArray
    """(2, 3) patient mm: guide tip and the point max-insertion along the needle."""


def start_sim_isys1(T_patient_robot_true: ArrayLike | None = None, *, port: int = 0) -> SimController:
    """A simulated iSYS1-like controller on 127.0.0.1 (``port=0``: the OS picks; read ``.port``), started.

    ``T_patient_robot_true`` is the simulated robot's true placement (only its ``SIM_`` truth uses it).
    """
    T = None if T_patient_robot_true is None else check_transform(T_patient_robot_true, "T_patient_robot_true")
    return SimController(SimControllerConfig(port=port, robot_config=ISYS1_ROBOT_CONFIG, T_patient_robot=T,
                                             require_registration=True)).start()


def align_isys1(
    client: RobotClient, model: ISys1Model, q: JointTarget, T_patient_robot: ArrayLike, *, timeout_s: float = 15.0
) -> AlignResult:
    """Send the registration and the set-points for ``q``, wait for the motion, return what is reported.

    Raises :class:`robot_link.isys1.UnreachablePlanError` (before sending anything) for joints outside the
    limits, and the client's errors (``RobotRefused``, ``RobotTimeout``, ``RobotDisconnected``) from the link.
    """
    T_pr = check_transform(T_patient_robot, "T_patient_robot")
    body = joints_setpoint_body(q, model)
    client.set_state("CALIBRATION")
    client.send_registration(invert_transform(T_pr, "T_patient_robot"))
    client.set_state("MANUAL")
    t_sent = time.time()
    client.move_joints(body["q"])
    target = tuple(int(v) for v in body["q"])
    js = client.wait_for_joint_state(lambda j: j.received_at > t_sent and not j.moving and j.q == target, timeout_s)
    # one more stream period so that CURRENT_POSITION of the final pose has arrived too
    t_idle = js.received_at
    js = client.wait_for_joint_state(lambda j: j.received_at > t_idle, timeout_s)
    q_rep = joints_from_steps(js.q, model)
    T_guide = T_pr @ model.forward(q_rep)
    cur = client.current_position
    return AlignResult(
        setpoint_steps=target,
        reported_steps=tuple(js.q),
        q_reported=q_rep,
        T_patient_guide=T_guide,
        T_patient_guide_controller=None if cur is None else np.asarray(cur, dtype=np.float64),
        guide_line_patient=model.guide_line_patient(q_rep, T_pr),
    )
