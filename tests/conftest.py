"""Shared fixtures."""

import pytest
from lerobot.datasets import LeRobotDataset

from tests.synthetic import write_steering_dataset


@pytest.fixture(scope="session")
def steering_dataset(tmp_path_factory) -> LeRobotDataset:
    """4 episodes x 16 frames of 64x64 stripe images with meta/caril.json (scale 2)."""
    return write_steering_dataset(tmp_path_factory.mktemp("data") / "synthetic")
