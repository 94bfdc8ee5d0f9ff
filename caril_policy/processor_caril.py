"""Pre/post-processing pipelines of the CARIL policy (LeRobot's default steps plus an image check).

Pre: rename -> add batch dim -> check the camera image (uint8 -> [0, 1] floats) -> device -> normalise (camera MEAN_STD;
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


def check_image(images: Tensor, key: str, shape: tuple[int, ...], *, raw: bool = False) -> Tensor:
    """``images`` as float, refusing (``ValueError`` naming ``key``) a batch that is not (B, *shape), holds NaN
    or inf, or is neither floating point nor uint8; uint8 images (0-255, as LeRobot's cameras give them) become
    floats in [0, 1]. ``raw``: the images have not been normalised yet, so float values outside [0, 1] (e.g.
    0-255 floats) are refused too."""
    if not isinstance(images, Tensor):
        raise ValueError(f"{key}: the policy takes a torch tensor of images, got {type(images).__name__}")
    if images.ndim != len(shape) + 1 or tuple(images.shape[1:]) != tuple(shape):
        raise ValueError(
            f"{key}: the policy takes images of shape (B, {', '.join(map(str, shape))}), got {tuple(images.shape)}"
        )
    if images.dtype == torch.uint8:
        return images.float() / 255.0
    if not images.is_floating_point():
        raise ValueError(f"{key}: the policy takes float images in [0, 1] or uint8 images, got {images.dtype}")
    if not torch.isfinite(images.sum(dtype=torch.float32)):  # any NaN or inf makes the sum so: one cheap pass
        raise ValueError(f"{key}: the image holds NaN or infinite values; the policy does not steer from them")
    if raw and images.numel() and not (images.min() >= 0.0 and images.max() <= 1.0):
        raise ValueError(
            f"{key}: float images must be in [0, 1] (LeRobot's convention), got values from {float(images.min()):g} "
            f"to {float(images.max()):g}; divide 0-255 images by 255, or pass them as uint8"
        )
    return images


@ProcessorStepRegistry.register(name="caril_image_check")
@dataclass
class ImageCheckStep(ObservationProcessorStep):
    """:func:`check_image` on the observation's raw ``key`` (shape (C, H, W)) before the normaliser; uint8 images
    become floats in [0, 1], anything else passes unchanged."""

    key: str
    shape: tuple[int, ...]

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        if self.key not in observation:
            raise ValueError(
                f"the observation has no {self.key!r} (the camera the policy drives from); it has {list(observation)}"
            )
        return {**observation, self.key: check_image(observation[self.key], self.key, self.shape, raw=True)}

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
