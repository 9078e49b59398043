"""The iSYS1 set-points go over the real RobotClient to the real simulated controller serving the iSYS1-like TOML,
and the forward kinematics of the joints it reports puts the guide on the planned line."""

from __future__ import annotations

import numpy as np
import pytest

from robot_link.client import RobotClient
from robot_link.errors import RobotRefused
from robot_link.isys1 import ISys1Model, JointTarget
from robot_link.isys1_link import align_isys1, start_sim_isys1
from robot_link.kinematics import SerialNeedleRobot
from robot_link.model_config import load_robot_config


def _point_line_distance(p: np.ndarray, T_guide: np.ndarray) -> float:
    w = p - T_guide[:3, 3]
    n = T_guide[:3, 2]
    return float(np.linalg.norm(w - (w @ n) * n))


def test_chain_model_equals_closed_form_model(model: ISys1Model) -> None:
    chain = SerialNeedleRobot(load_robot_config(model.config.source))
    assert chain.joint_names == ["X", "Y", "A", "B", "insertion"]
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = JointTarget(*rng.uniform(-20, 20, 2), *rng.uniform(-30, 30, 2))
        np.testing.assert_allclose(chain.guide_pose([*q.as_list(), 0.0]), model.forward(q), atol=1e-9)


def test_align_over_the_link_puts_the_guide_on_the_planned_line(model: ISys1Model) -> None:
    rot = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # robot +z = patient -y (anterior)
    T_pr = np.eye(4)
    T_pr[:3, :3] = rot
    T_pr[:3, 3] = [-12.0, -34.0, 6.0]
    entry_r, target_r = np.array([7.0, -4.0, 60.0]), np.array([-9.0, 13.0, 140.0])
    entry, target = rot @ entry_r + T_pr[:3, 3], rot @ target_r + T_pr[:3, 3]
    sol = model.solve_path(entry, target, T_pr)
    assert sol.reachable, sol.reasons
    ctl = start_sim_isys1(T_pr)
    try:
        with RobotClient(port=ctl.port, timeout_s=3.0) as client:
            res = align_isys1(client, model, sol.q, T_pr)
            assert res.reported_steps == res.setpoint_steps and res.setpoint_steps != (0, 0, 0, 0, 0)
            assert ctl.truth().q_believed == res.reported_steps
            # the guide from the reported joints passes through entry and target (rounding to 0.05 mm / 0.05 deg)
            for p in (entry, target):
                assert _point_line_distance(p, res.T_patient_guide) < 0.15
            assert res.T_patient_guide_controller is not None  # the controller's own FK agrees
            np.testing.assert_allclose(res.T_patient_guide_controller, res.T_patient_guide, atol=1e-3)
            np.testing.assert_allclose(res.guide_line_patient[0], res.T_patient_guide[:3, 3])
            # beyond the limits the controller refuses (checked there too, not only in the console)
            with pytest.raises(RobotRefused) as e:
                client.move_joints([401, 0, 0, 0, 0])
            assert e.value.reason == "outOfLimits"
    finally:
        ctl.stop()
