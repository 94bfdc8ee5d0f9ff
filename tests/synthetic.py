"""Small real LeRobotDatasets written to disk by the tests themselves, and a tiny real policy."""

import numpy as np
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.datasets import LeRobotDataset

from caril_policy import CarilConfig, CarilPolicy, make_caril_pre_post_processors
from caril_policy.data.metadata import write_caril_metadata

STEERING_SCALE = 2.0


def stripe_image(steering: float, size: int) -> np.ndarray:
    """A dark frame with a bright vertical stripe whose column encodes the steering value."""
    image = np.full((size, size, 3), 40, dtype=np.uint8)
    column = round(float(np.clip(steering * STEERING_SCALE, -1, 1) + 1) / 2 * (size - 4))
    image[:, column : column + 4] = 230
    return image


def write_steering_dataset(
    root,
    *,
    image_key: str = "observation.images.front",
    episodes: int = 4,
    frames: int = 16,
    size: int = 64,
    action_shape: tuple[int, ...] = (1,),
    caril_metadata: bool = True,
    extra_image_key: str | None = None,
    use_videos: bool = False,
) -> LeRobotDataset:
    """A LeRobotDataset of stripe images labelled with the steering they encode."""
    image_feature = {
        "dtype": "video" if use_videos else "image",
        "shape": (size, size, 3),
        "names": ["height", "width", "channels"],
    }
    features = {
        image_key: image_feature,
        "action": {"dtype": "float32", "shape": action_shape, "names": None},
    }
    if extra_image_key:
        features[extra_image_key] = image_feature
    dataset = LeRobotDataset.create("local/synthetic", fps=10, features=features, root=root, use_videos=use_videos)
    rng = np.random.default_rng(0)
    for _ in range(episodes):
        for steering in rng.uniform(-0.5, 0.5, frames):
            frame = {
                image_key: stripe_image(steering, size),
                "action": np.full(action_shape, steering, dtype=np.float32),
                "task": "town_a mixed",
            }
            if extra_image_key:
                frame[extra_image_key] = frame[image_key]
            dataset.add_frame(frame)
        dataset.save_episode()
    dataset.finalize()
    if caril_metadata:
        write_caril_metadata(root, {"steering_scale": STEERING_SCALE, "steering_range_rad": 0.6})
    return LeRobotDataset("local/synthetic", root=root)


def pilotnet_policy(image_key: str = "observation.images.front", size: int = 64):
    """An untrained ``size`` x ``size`` pilotnet CarilPolicy (scale 1, CPU) and its pre/post processors."""
    config = CarilConfig(
        backbone="pilotnet",
        pretrained_backbone_weights=None,
        device="cpu",
        steering_scale=1.0,
        input_features={image_key: PolicyFeature(FeatureType.VISUAL, (3, size, size))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (1,))},
    )
    stats = {image_key: {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.25)}}
    return CarilPolicy(config), *make_caril_pre_post_processors(config, stats)
