"""Fixtures of the worker-level procedure tests."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from robot_link import RobotClient, SimController, SimControllerConfig


@pytest.fixture()
def client() -> Iterator[RobotClient]:
    """The real robot client connected to a simulated controller on loopback (fast steppers, no skips)."""
    with SimController(SimControllerConfig(port=0, step_rate_loaded_hz=400.0, step_rate_unloaded_hz=400.0)) as ctl, \
            RobotClient(port=ctl.port, timeout_s=3.0, watchdog_s=1.5) as c:
        c.wait_for_joint_state(lambda js: True, 2.0)
        yield c
