"""Pre/post-processing pipelines of the CARIL policy (LeRobot's default pair).

Pre: rename -> add batch dim -> device -> normalise (camera MEAN_STD; lerobot-train puts ImageNet
statistics there by default). Post: unnormalise (the action is IDENTITY: steering_scale does the units)
-> cpu.
"""

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from caril_policy.configuration_caril import CarilConfig


def make_caril_pre_post_processors(
    config: CarilConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Build the CARIL pipelines from the policy config and the dataset statistics."""
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
