"""Shared set-ups for the fluoroscopy tests: small simulated C-arms and the robot's sphere layout."""

from __future__ import annotations

import numpy as np
import pytest

from robot_link.isys1 import ISys1Model


@pytest.fixture(scope="session")
def model() -> ISys1Model:
    return ISys1Model()


@pytest.fixture(scope="session")
def layout(model: ISys1Model) -> np.ndarray:
    return model.config.spheres_mm
