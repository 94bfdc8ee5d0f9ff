"""``--steering-range auto``: pilot runs at a tiny image size choose the steering range of a collection."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from caril_policy.data.collect.dart import drive, episode_route, episode_seed, make_env

RANGE_STEP_DEG = 5.0
PILOT_IMAGE_SIZE = (16, 16)
PILOT_SCENARIOS_PER_EPISODE = 4


def pilot_roads(config: dict[str, Any]) -> list[tuple[Any, list[int]]]:
    """(road, episode seeds) of the pilot runs: ``pilot_episodes_per_route`` episodes of every (town,
    route), or, for a scenario collection, that many times ``PILOT_SCENARIOS_PER_EPISODE`` scenarios of
    the distribution (a pilot stream of their own), one episode each."""
    repeats = range(config["pilot_episodes_per_route"])
    if config.get("scenarios"):
        indices = range(config["pilot_episodes_per_route"] * PILOT_SCENARIOS_PER_EPISODE)
        return [
            (episode_route(config, "", "", i, stream="pilot"), [episode_seed(config["seed"], "", "", i, "pilot")])
            for i in indices
        ]
    return [
        (
            episode_route(config, town, route),
            [episode_seed(config["seed"], town, route, r, stream="pilot") for r in repeats],
        )
        for town in config["towns"]
        for route in config["routes"]
    ]


def choose_steering_range(config: dict[str, Any], log=print) -> tuple[float, dict[str, Any]]:
    """Steering range [rad] of the plan and the record of how it was chosen."""
    if config["steering_range"] != "auto":
        rad = math.radians(float(config["steering_range"]))
        return rad, {"mode": "given", "steering_range_deg": float(config["steering_range"])}
    step = config["range_step_deg"]
    cap = math.floor(config["range_cap_deg"] / step + 1e-9) * step
    limit = config["range_max_saturated"]
    candidates = [step * k for k in range(1, round(cap / step) + 1)]
    pilots = []

    def pilot(range_deg: float) -> np.ndarray:
        started = time.perf_counter()
        angles = []
        for road, seeds in pilot_roads(config):
            env = make_env(config, road, math.radians(range_deg), config["pilot_image_size"])
            for seed in seeds:
                angles.append(np.degrees(np.abs(drive(env, seed, config)["expert_steering"])))
            env.close()
        angles = np.concatenate(angles)
        share = float((angles > range_deg + 1e-9).mean())
        pilots.append(
            {
                "steering_range_deg": range_deg,
                "frames": len(angles),
                "saturated_share": share,
                "abs_expert_deg_q50": float(np.quantile(angles, 0.5)),
                "abs_expert_deg_q99": float(np.quantile(angles, 0.99)),
                "abs_expert_deg_max": float(angles.max()),
                "seconds": round(time.perf_counter() - started, 2),
            }
        )
        log(
            f"pilot at {range_deg:g} deg: {len(angles)} frames, {share:.2%} of expert angles beyond it "
            f"(limit {limit:.1%}), 99% of |expert| <= {pilots[-1]['abs_expert_deg_q99']:.1f} deg"
        )
        return angles

    # Scan upwards: the first candidate whose OWN pilot keeps the share within the limit. The noise
    # is in action units, so it grows in radians with the range and the states visited (and the
    # corrections they need) change with it: each candidate has to be piloted at its own range.
    chosen = cap
    for candidate in candidates:
        angles = pilot(candidate)
        if (angles > candidate + 1e-9).mean() <= limit:
            chosen = candidate
            break
    return math.radians(chosen), {
        "mode": "auto",
        "steering_range_deg": chosen,
        "rule": (
            f"smallest multiple of {step:g} deg (at most the expert's max steering angle, {cap:g} deg) "
            f"whose own pilot run has <= {limit:.1%} of expert steering angles beyond it"
        ),
        "max_saturated": limit,
        "cap_deg": cap,
        "pilot_episodes_per_route": config["pilot_episodes_per_route"],
        "pilot_image_size": config["pilot_image_size"],
        "pilots": pilots,
    }
