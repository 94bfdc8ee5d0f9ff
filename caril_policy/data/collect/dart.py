"""DART episodes: each episode's seed, its env, and driving it with ``clip(expert + OU noise, -1, 1)``."""

from __future__ import annotations

import math
import zlib
from typing import Any

import numpy as np

from caril_policy.sim import CarilDrivingEnv, OrnsteinUhlenbeckNoise, World, draw_scenario
from caril_policy.sim.roads import town_route

NOISE_STREAM = 0x0DA7  # extra entropy word: the noise generator of an episode


def episode_seed(base_seed: int, town: str, route: str, repeat: int, stream: str = "record") -> int:
    """A 32-bit seed for one episode, from the base seed and the episode's NAME (not its order)."""
    words = [base_seed, zlib.crc32(town.encode()), zlib.crc32(route.encode()), repeat, zlib.crc32(stream.encode())]
    return int(np.random.SeedSequence(words).generate_state(1, dtype=np.uint32)[0])


def collection_world(config: dict[str, Any], steering_range_rad: float, image_size=None):
    """The :class:`~caril_policy.sim.world.World` a collection records in (no disturbance: the noise is
    the expert's); ``image_size`` overrides the config's (pilot runs)."""

    return World(
        image_size=tuple(image_size or config["image_size"]),
        camera=config["camera"],
        palette=config["palette"],
        speed=config["speed"],
        policy_frequency=config["fps"],
        steering_range=steering_range_rad,
        lane_margin=config["lane_margin"],
        max_steps=config["max_steps"],
        initial_offset=config["initial_offset_m"],
        initial_heading=math.radians(config["initial_heading_deg"]),
    )


def episode_route(config: dict[str, Any], town: str, route: str, index: int | None = None, stream: str = "record"):
    """The road of an episode: route ``route`` of town ``town``, or scenario ``index`` of the
    distribution named by ``config["scenarios"]`` (then ``town`` is that name)."""

    if config.get("scenarios"):
        return draw_scenario(config["scenarios"], index, config["seed"], stream).route
    return town_route(town, route)


def make_env(config: dict[str, Any], route, steering_range_rad: float, image_size=None):
    """The driving env of a collection's episode on the road ``route`` (a RouteSpec)."""

    return CarilDrivingEnv(route=route, world=collection_world(config, steering_range_rad, image_size))


def drive(env, seed: int, config: dict[str, Any], on_frame=None) -> dict[str, Any]:
    """One DART episode: execute clip(expert + OU noise); call ``on_frame(obs, info, executed)``."""

    noise_cfg = config["noise"]
    noise = OrnsteinUhlenbeckNoise(
        noise_cfg["theta"], noise_cfg["sigma"], 1.0 / config["fps"], np.random.default_rng([seed, NOISE_STREAM])
    )
    obs, info = env.reset(seed=seed)
    steps = 0
    expert = []
    while True:
        label = float(info["expert_action"])
        executed = min(max(label + noise.sample(), -1.0), 1.0)
        expert.append(info["expert_steering"])
        if on_frame is not None:
            on_frame(obs, info, executed)
        obs, _, terminated, truncated, info = env.step(np.array([executed], dtype=np.float32))
        steps += 1
        if terminated or truncated:
            return {
                "frames": steps,
                "goal_reached": bool(info["goal_reached"]),
                "off_road": bool(info["off_road"]),
                "truncated": bool(truncated),
                "final_progress_fraction": float(info["progress_fraction"]),
                "expert_steering": np.asarray(expert, dtype=np.float64),
            }
