"""Pre/post-processing pipelines of the CARIL policy (LeRobot's default steps plus an image check).

Pre: rename -> add batch dim -> check the camera image -> device -> normalise (camera MEAN_STD;
lerobot-train puts ImageNet statistics there by default). Post: unnormalise (the action is IDENTITY:
steering_scale does the units) -> cpu. The check runs before the normaliser, which would silently
broadcast a 1-channel image to RGB; ``CarilPolicy.select_action`` runs it again for callers without
the pipeline.
"""

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
)
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines
from torch import Tensor

from caril_policy.configuration_caril import CarilConfig


def check_image(images: Tensor, key: str, shape: tuple[int, ...]) -> None:
    """Refuse a batch of camera images that is not (B, *shape) or holds NaN or inf, naming ``key``."""
    if images.ndim != len(shape) + 1 or tuple(images.shape[1:]) != tuple(shape):
        raise ValueError(
            f"{key}: the policy takes images of shape (B, {', '.join(map(str, shape))}), got {tuple(images.shape)}"
        )
    if not torch.isfinite(images.sum(dtype=torch.float32)):  # any NaN or inf makes the sum so: one cheap pass
        raise ValueError(f"{key}: the image holds NaN or infinite values; the policy does not steer from them")


@ProcessorStepRegistry.register(name="caril_image_check")
@dataclass
class ImageCheckStep(ObservationProcessorStep):
    """:func:`check_image` on the observation's ``key`` (shape (C, H, W)); the observation passes unchanged."""

    key: str
    shape: tuple[int, ...]

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        check_image(observation[self.key], self.key, self.shape)
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"key": self.key, "shape": list(self.shape)}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def make_caril_pre_post_processors(
    config: CarilConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Build the CARIL pipelines from the policy config and the dataset statistics."""
    steps = make_default_policy_processor_steps(config, dataset_stats, normalizer_device=config.device)
    key = config.image_feature_key
    check = ImageCheckStep(key, tuple(config.image_features[key].shape))
    return make_policy_processor_pipelines(
        input_steps=[steps.rename_observations, steps.add_batch_dim, check, steps.to_device, steps.normalize],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
