"""The benchmarks' policy: untrained weights (inference cost does not depend on them) and its processors."""

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION

from caril_policy import CarilConfig, CarilPolicy, make_caril_pre_post_processors

IMAGE = "observation.images.front"


def untrained_policy(backbone: str, size: int, steering_scale: float = 1.25):
    """An eval-mode CarilPolicy for ``size`` x ``size`` images on the CPU, with its pre/post processors."""
    config = CarilConfig(
        backbone=backbone,
        pretrained_backbone_weights=None,
        device="cpu",
        steering_scale=steering_scale,
        input_features={IMAGE: PolicyFeature(FeatureType.VISUAL, (3, size, size))},
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (1,))},
    )
    stats = {IMAGE: {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.25)}}
    return CarilPolicy(config).eval(), *make_caril_pre_post_processors(config, stats)
