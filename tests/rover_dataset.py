"""A small real LeRobotDataset of the shape LeRobot's EarthRover Mini Plus robot records (``lerobot-record``).

The features come from the robot class itself (``observation_features`` / ``action_features`` through
LeRobot's ``hw_to_dataset_features``, as ``lerobot-record`` builds them), with the cameras shrunk from
480x640 to ``height`` x ``width``: two cameras ``front`` and ``rear``, the telemetry as ``observation.state``
and the action ``[linear_velocity, angular_velocity]`` in [-1, 1].
"""

from pathlib import Path

import numpy as np
from lerobot.datasets import LeRobotDataset
from lerobot.robots.earthrover_mini_plus import EarthRoverMiniPlus, EarthRoverMiniPlusConfig
from lerobot.utils.constants import ACTION, OBS_STATE, OBS_STR
from lerobot.utils.feature_utils import hw_to_dataset_features

ROVER_ACTION_NAMES = ["linear_velocity", "angular_velocity"]


def rover_features(
    calibration_dir: Path, height: int = 64, width: int = 80, cameras=("front", "rear"), state: bool = True
) -> dict:
    """The dataset features ``lerobot-record`` writes for the EarthRover robot, cameras ``height`` x ``width``
    (renamed to ``cameras``) and stored as PNG; ``state=False`` leaves the telemetry out."""
    robot = EarthRoverMiniPlus(EarthRoverMiniPlusConfig(calibration_dir=calibration_dir))
    observation = {key: value for key, value in robot.observation_features.items() if state or value is not float}
    for old, new in zip(("front", "rear"), cameras, strict=True):
        del observation[old]
        observation[new] = (height, width, 3)
    features = hw_to_dataset_features(robot.action_features, ACTION, use_video=False)
    features |= hw_to_dataset_features(observation, OBS_STR, use_video=False)
    assert features[ACTION]["names"] == ROVER_ACTION_NAMES
    return features


def rover_image(angular: float, height: int, width: int) -> np.ndarray:
    """A dark frame with a bright stripe whose column encodes the angular velocity."""
    image = np.full((height, width, 3), 40, dtype=np.uint8)
    column = round((float(np.clip(angular, -1, 1)) + 1) / 2 * (width - 4))
    image[:, column : column + 4] = 230
    return image


def write_rover_dataset(
    root: Path,
    *,
    episodes: int = 3,
    frames: int = 12,
    height: int = 64,
    width: int = 80,
    cameras=("front", "rear"),
    task: str = "drive the rover along the road",
    state: bool = True,
) -> LeRobotDataset:
    """A LeRobotDataset in the EarthRover's format: angular velocity in [-0.6, 0.6] drawn per frame, linear
    velocity in [0.2, 0.8], telemetry of the right length (noise), the rear camera a flipped front one."""
    features = rover_features(Path(root).parent / f"{Path(root).name}_calibration", height, width, cameras, state)
    dataset = LeRobotDataset.create("local/rover", fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(episodes):
        for _ in range(frames):
            linear, angular = rng.uniform(0.2, 0.8), rng.uniform(-0.6, 0.6)
            front = rover_image(angular, height, width)
            frame = {
                f"{OBS_STR}.images.{cameras[0]}": front,
                f"{OBS_STR}.images.{cameras[1]}": np.ascontiguousarray(front[::-1]),
                ACTION: np.array([linear, angular], dtype=np.float32),
                "task": task,
            }
            if state:
                frame[OBS_STATE] = rng.normal(size=features[OBS_STATE]["shape"][0]).astype(np.float32)
            dataset.add_frame(frame)
        dataset.save_episode()
    dataset.finalize()
    return LeRobotDataset("local/rover", root=root)
