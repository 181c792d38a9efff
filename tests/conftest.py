"""Shared fixtures for the tests."""

from __future__ import annotations

import numpy as np
import pytest

# Scripts the ROS 2 tests run under the ROS 2 interpreter (rclpy at import): not test modules.
collect_ignore = ["ros2_nodes", "site_nodes"]


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
