"""The plan of a collection (``plan.json``): its settings, steering range, features and every episode
with its seed, fixed before any episode is recorded; a resumed run must match it."""

from __future__ import annotations

import shlex
from typing import Any

from caril_policy.data.collect.dart import episode_seed
from caril_policy.data.collect.shards import Staging
from caril_policy.data.collect.steering_range import choose_steering_range
from caril_policy.data.metadata import raw_features
from caril_policy.sim import draw_scenarios

# Settings that do not change the data, so a resumed run may change them.
NON_PLAN_KEYS = ("workers", "image_writer_threads")


def plan_identity(config: dict[str, Any]) -> dict[str, Any]:
    """The settings that fix the data: ``config`` without ``NON_PLAN_KEYS``."""
    return {k: v for k, v in config.items() if k not in NON_PLAN_KEYS}


def plan_episodes(config: dict[str, Any]) -> list[dict[str, Any]]:
    """Every (town, route, repeat) episode in plan order, with its seed; for a scenario collection,
    one episode on each of the distribution's first ``episodes_per_route`` scenarios (record stream)."""
    if config.get("scenarios"):
        scenarios = draw_scenarios(config["scenarios"], config["episodes_per_route"], config["seed"], "record")
        return [
            {
                "plan_index": i,
                "town": s.suite,
                "route": s.route.name,
                "repeat": 0,
                "seed": s.seed,
                "scenario_index": s.index,
            }
            for i, s in enumerate(scenarios)
        ]
    episodes = []
    for town in config["towns"]:
        for route in config["routes"]:
            for repeat in range(config["episodes_per_route"]):
                episodes.append(
                    {
                        "plan_index": len(episodes),
                        "town": town,
                        "route": route,
                        "repeat": repeat,
                        "seed": episode_seed(config["seed"], town, route, repeat),
                    }
                )
    return episodes


def new_plan(config: dict[str, Any], staging: Staging, argv: list[str], log=print) -> dict[str, Any]:
    """Choose the steering range, plan every episode and write ``plan.json``; returns the plan read back."""
    steering_range_rad, range_choice = choose_steering_range(config, log)
    plan = {
        "repo_id": config["repo_id"],
        "config": plan_identity(config),
        "command": "caril-collect " + shlex.join(argv),
        "steering_range_rad": steering_range_rad,
        "steering_range_deg": float(range_choice["steering_range_deg"]),
        "steering_range_choice": range_choice,
        "features": {
            k: {**v, "shape": list(v["shape"])}
            for k, v in raw_features(tuple(config["image_size"]), config["camera"], config["storage"]).items()
        },
        "episodes": plan_episodes(config),
    }
    staging.create(plan)
    return staging.read_plan()


def plan_for_run(plan: dict[str, Any], config: dict[str, Any]) -> dict[str, Any]:
    """``plan`` as this run records it: feature shapes as tuples, this run's ``NON_PLAN_KEYS`` settings."""
    return {
        **plan,
        "features": {k: {**v, "shape": tuple(v["shape"])} for k, v in plan["features"].items()},
        "config": {**plan["config"], **{key: config[key] for key in NON_PLAN_KEYS}},
    }


def plan_differences(plan: dict[str, Any], config: dict[str, Any]) -> list[str]:
    """``"key: was .., now .."`` for every data setting in which ``config`` differs from ``plan``."""
    return _differences(plan.get("config", {}), plan_identity(config))


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{key}.")
        elif _normalise(a) != _normalise(b):
            out.append(f"{prefix}{key}: was {a!r}, now {b!r}")
    return out


def _normalise(value):
    if isinstance(value, tuple):
        return list(value)
    return value
