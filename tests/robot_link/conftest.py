"""Fixtures: a real simulated controller on a loopback port (port 0) and the real client."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from robot_link_helpers import FAST_HZ

from robot_link import RobotClient, SimController, SimControllerConfig


@pytest.fixture()
def controller() -> Iterator[SimController]:
    with SimController(SimControllerConfig(port=0, step_rate_loaded_hz=FAST_HZ, step_rate_unloaded_hz=FAST_HZ)) as ctl:
        yield ctl


@pytest.fixture()
def client(controller: SimController) -> Iterator[RobotClient]:
    # A watchdog longer than the contract's 0.5 s so a loaded CI machine cannot trip it by accident;
    # the watchdog test uses its own client with the contract's 0.5 s.
    with RobotClient(port=controller.port, timeout_s=3.0, watchdog_s=1.5) as c:
        c.wait_for_joint_state(lambda js: True, 2.0)
        yield c


