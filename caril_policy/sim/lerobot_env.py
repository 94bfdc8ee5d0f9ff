"""The driving world as a LeRobot env: ``--env.type=caril_driving --env.task=<route>``.

``lerobot-eval --policy.path=<checkpoint> --env.type=caril_driving --env.task=two_turn`` (or eval
during ``lerobot-train``) drives the policy in :class:`~caril_policy.sim.driving_env.CarilDrivingEnv`:
the camera frame reaches the policy as ``observation.images.<camera>``, success is reaching the goal
without leaving the lane (``info["is_success"]``), and episode ``i`` is reset with seed ``--seed + i``
(spawn offset and disturbance drawn from it). The image size, camera, steering range and speed must
match the data the policy was trained on (the defaults match ``caril-collect``'s defaults).
"""

import re
from dataclasses import dataclass

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES

from caril_policy.cli_support import ConfigError
from caril_policy.sim.driving_env import (
    DEFAULT_INITIAL_OFFSET,
    DEFAULT_POLICY_FREQUENCY,
    DEFAULT_SPEED,
    DEFAULT_STEERING_RANGE,
    ENV_ID,
    CarilDrivingEnv,
    default_max_steps,
)
from caril_policy.sim.roads import build_route

ENV_TYPE = "caril_driving"
# The env's keyword arguments whose config field (--env.<field>) is named differently.
_RENAMED = {
    "route": "task",
    "image_size": "image_height/--env.image_width",
    "policy_frequency": "fps",
    "max_steps": "episode_length",
}


@EnvConfig.register_subclass(ENV_TYPE)
@dataclass
class CarilDrivingEnvConfig(EnvConfig):
    """``task`` is the route (straight, one_turn, two_turn, mixed); the other fields are the env's
    keyword arguments (see :class:`~caril_policy.sim.driving_env.CarilDrivingEnv`)."""

    task: str | None = "two_turn"
    town: str = "town_b"
    fps: int = DEFAULT_POLICY_FREQUENCY
    image_height: int = 160
    image_width: int = 160
    camera: str = "front"
    palette: str = "default"
    speed: float = DEFAULT_SPEED
    steering_range: float = DEFAULT_STEERING_RANGE
    lane_margin: float = 0.0
    initial_offset: float = DEFAULT_INITIAL_OFFSET
    initial_heading: float = 0.0
    disturbance_sigma: float = 0.0
    disturbance_theta: float = 0.15
    episode_length: int | None = None

    def __post_init__(self) -> None:
        self._check()
        pixels = f"pixels/{self.camera}"
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(1,)),
            pixels: PolicyFeature(type=FeatureType.VISUAL, shape=(self.image_height, self.image_width, 3)),
        }
        self.features_map = {ACTION: ACTION, pixels: f"{OBS_IMAGES}.{self.camera}"}

    def _check(self) -> None:
        """Build the env once, so that lerobot-eval and lerobot-train report a bad ``--env.*`` value (a
        :class:`~caril_policy.cli_support.ConfigError` naming the flag) with the env's own checks before any work."""
        try:
            CarilDrivingEnv(**self._env_kwargs(), max_steps=self.episode_length or None).close()
        except ValueError as error:
            pattern = r"\b(" + "|".join([*self._env_kwargs(), "max_steps"]) + r")\b"
            message = re.sub(pattern, lambda m: "--env." + _RENAMED.get(m[1], m[1]), str(error), count=1)
            raise ConfigError(f"--env.type={ENV_TYPE}: {message}") from None

    @property
    def gym_id(self) -> str:
        return ENV_ID

    @property
    def gym_kwargs(self) -> dict:
        steps = self.episode_length or default_max_steps(build_route(self.town, self.task).length, self.speed, self.fps)
        return {**self._env_kwargs(), "max_steps": steps, "max_episode_steps": steps}

    def _env_kwargs(self) -> dict:
        """The env's keyword arguments but its time limit."""
        return {
            "town": self.town,
            "route": self.task,
            "image_size": (self.image_height, self.image_width),
            "camera": self.camera,
            "palette": self.palette,
            "speed": self.speed,
            "policy_frequency": self.fps,
            "steering_range": self.steering_range,
            "lane_margin": self.lane_margin,
            "initial_offset": self.initial_offset,
            "initial_heading": self.initial_heading,
            "disturbance_sigma": self.disturbance_sigma,
            "disturbance_theta": self.disturbance_theta,
            "render_mode": "rgb_array",
        }
