"""Shared fixtures."""

import pytest
import torch
from lerobot.datasets import LeRobotDataset

from caril_policy.evaluation.closed_loop.arms import LoadedPolicy
from tests.synthetic import pilotnet_policy, write_steering_dataset


@pytest.fixture(scope="session")
def steering_dataset(tmp_path_factory) -> LeRobotDataset:
    """4 episodes x 16 frames of 64x64 stripe images with meta/caril.json (scale 2)."""
    return write_steering_dataset(tmp_path_factory.mktemp("data") / "synthetic")


@pytest.fixture(scope="module")
def steering_policy() -> LoadedPolicy:
    """A 64x64 pilotnet policy whose classifier is sure of the rightmost bin: the heads disagree everywhere
    (case 2 while the regression is near zero)."""
    torch.manual_seed(0)
    policy, preprocessor, postprocessor = pilotnet_policy()
    with torch.no_grad():
        policy.model.classification_head[-1].bias[10] = 30.0
    return LoadedPolicy("untrained", policy, preprocessor, postprocessor)
