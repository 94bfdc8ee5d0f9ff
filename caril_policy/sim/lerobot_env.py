"""The driving world as a LeRobot env: ``--env.type=caril_driving --env.task=<route>``.

``lerobot-eval --policy.path=<checkpoint> --env.type=caril_driving --env.task=two_turn`` (or eval
during ``lerobot-train``) drives the policy in :class:`~caril_policy.sim.driving_env.CarilDrivingEnv`:
the camera frame reaches the policy as ``observation.images.<camera>``, success is reaching the goal
without leaving the lane (``info["is_success"]``), and episode ``i`` is reset with seed ``--seed + i``
(spawn offset and disturbance drawn from it). The image size, camera, steering range and speed must
match the data the policy was trained on (the defaults are :class:`~caril_policy.sim.world.World`'s, as
in ``caril-collect``).
"""

import re
from dataclasses import dataclass, fields

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES

from caril_policy.cli_support import ConfigError
from caril_policy.sim.driving_env import ENV_ID, default_max_steps
from caril_policy.sim.roads import build_route, check_town_and_route
from caril_policy.sim.world import World

ENV_TYPE = "caril_driving"
_DEFAULT = World()
# The world's settings whose config field (--env.<field>) is named differently.
_RENAMED = {
    "route": "task",
    "image_size": "image_height/--env.image_width",
    "policy_frequency": "fps",
    "max_steps": "episode_length",
}


@EnvConfig.register_subclass(ENV_TYPE)
@dataclass
class CarilDrivingEnvConfig(EnvConfig):
    """``task`` is the route (straight, one_turn, two_turn, mixed) of ``town``; the other fields are
    those of :class:`~caril_policy.sim.world.World` (``fps`` is its ``policy_frequency``, the image size
    is split in two), with the same defaults."""

    task: str | None = "two_turn"
    town: str = "town_b"
    fps: int = _DEFAULT.policy_frequency
    image_height: int = _DEFAULT.image_size[0]
    image_width: int = _DEFAULT.image_size[1]
    camera: str = _DEFAULT.camera
    palette: str = _DEFAULT.palette
    speed: float = _DEFAULT.speed
    steering_range: float = _DEFAULT.steering_range
    lane_margin: float = _DEFAULT.lane_margin
    initial_offset: float = _DEFAULT.initial_offset
    initial_heading: float = _DEFAULT.initial_heading
    disturbance_sigma: float = _DEFAULT.disturbance_sigma
    disturbance_theta: float = _DEFAULT.disturbance_theta
    episode_length: int | None = None

    def __post_init__(self) -> None:
        try:
            check_town_and_route(self.town, self.task)
            world = self.world  # validates every setting
        except ValueError as error:
            names = ["town", "route", *(f.name for f in fields(World))]
            pattern = r"\b(" + "|".join(names) + r")\b"
            message = re.sub(pattern, lambda m: "--env." + _RENAMED.get(m[1], m[1]), str(error), count=1)
            raise ConfigError(f"--env.type={ENV_TYPE}: {message}") from None
        pixels = f"pixels/{world.camera}"
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(1,)),
            pixels: PolicyFeature(type=FeatureType.VISUAL, shape=(*world.image_size, 3)),
        }
        self.features_map = {ACTION: ACTION, pixels: f"{OBS_IMAGES}.{world.camera}"}

    @property
    def world(self) -> World:
        """The env's settings; the time limit from the route's length unless ``episode_length`` is set."""
        world = World(
            image_size=(self.image_height, self.image_width),
            camera=self.camera,
            palette=self.palette,
            speed=self.speed,
            policy_frequency=self.fps,
            steering_range=self.steering_range,
            lane_margin=self.lane_margin,
            initial_offset=self.initial_offset,
            initial_heading=self.initial_heading,
            disturbance_sigma=self.disturbance_sigma,
            disturbance_theta=self.disturbance_theta,
            max_steps=self.episode_length,
        )
        if world.max_steps is not None:
            return world
        return world.replace(
            max_steps=default_max_steps(build_route(self.town, self.task).length, self.speed, self.fps)
        )

    @property
    def gym_id(self) -> str:
        return ENV_ID

    @property
    def gym_kwargs(self) -> dict:
        world = self.world
        return {
            "town": self.town,
            "route": self.task,
            "world": world,
            "max_episode_steps": world.max_steps,
            "render_mode": "rgb_array",
        }
