"""The driving world as a LeRobot env: ``--env.type=caril_driving --env.task=<route>``.

``lerobot-eval --policy.path=<checkpoint> --env.type=caril_driving --env.task=two_turn`` (or eval
during ``lerobot-train``) drives the policy in :class:`~caril_policy.sim.driving_env.CarilDrivingEnv`:
the camera frame reaches the policy as ``observation.images.<camera>``, success is reaching the goal
without leaving the lane (``info["is_success"]``), and episode ``i`` is reset with seed ``--seed + i``
(spawn offset and disturbance drawn from it). The env's settings are those of
:class:`~caril_policy.sim.world.World` (same defaults as ``caril-collect``). A CARIL checkpoint carries the
world it was trained in, and ``lerobot-eval`` refuses, before any work, an env whose steering range, image
size or camera differ from it (:meth:`CarilDrivingEnvConfig.check_policy`, run by
:func:`caril_policy.lerobot_patches.install_lerobot_eval_world_check`); ``--env.allow_world_mismatch=true``
drives it anyway, with a warning.
"""

import logging
import re
from dataclasses import dataclass, fields

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES

from caril_policy.cli_support import ConfigError
from caril_policy.configuration_caril import CarilConfig
from caril_policy.sim.driving_env import ENV_ID, default_max_steps
from caril_policy.sim.roads import build_route, check_town_and_route
from caril_policy.sim.world import World

ENV_TYPE = "caril_driving"
OVERRIDE_FLAG = "--env.allow_world_mismatch=true"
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
    is split in two), with the same defaults. ``allow_world_mismatch`` lets :meth:`check_policy` pass (with
    a warning) a CARIL policy trained with another steering range, image size or camera."""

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
    allow_world_mismatch: bool = False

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

    def check_policy(self, policy_config) -> None:
        """Refuse to drive a CARIL policy in a world it was not trained in.

        Raises :class:`~caril_policy.cli_support.ConfigError` (naming each ``--env.*`` flag, the policy's value
        and the env's) when the steering range, image size or camera differ from the policy's
        :meth:`~caril_policy.configuration_caril.CarilConfig.trained_world`; with ``allow_world_mismatch``
        it logs that as a warning instead. A checkpoint's invalid world is a ``ConfigError`` too; one that
        records no world passes with a note; another policy (or none) passes silently.
        """
        if not isinstance(policy_config, CarilConfig):
            return
        try:
            trained = policy_config.trained_world()
        except ValueError as error:
            raise ConfigError(
                f"--policy.path: the checkpoint's training world (its config.json 'world') is not valid: {error}"
            ) from None
        if trained is None:
            logging.info(
                "--env.type=%s: the policy's checkpoint records no training world (trained before worlds "
                "travelled with checkpoints, or not on caril-collect data): its steering range, image size and "
                "camera are not checked against the env's",
                ENV_TYPE,
            )
            return
        used = self.world
        flags = []
        for name, (theirs, ours) in trained.differences(used).items():
            if name == "image_size":
                pairs = zip(("image_height", "image_width"), theirs, ours, strict=True)
                flags += [(flag, t, o) for flag, t, o in pairs if t != o]
            else:
                flags.append((name, theirs, ours))
        if not flags:
            return
        listed = "; ".join(f"--env.{flag}={ours} (the policy's: {theirs})" for flag, theirs, ours in flags)
        if self.allow_world_mismatch:
            logging.warning("%s: driving the policy in a world it was not trained in: %s", OVERRIDE_FLAG, listed)
            return
        raise ConfigError(
            f"--env.type={ENV_TYPE}: the env differs from the world the policy was trained in: {listed}. Set "
            f"these to the policy's values, or pass {OVERRIDE_FLAG} to drive the policy in this world anyway"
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
