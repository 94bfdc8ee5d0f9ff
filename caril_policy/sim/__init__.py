"""The driving world: routes on highway-env roads, camera renderers, the expert and the gym env.

Importing :mod:`caril_policy.sim.driving_env` registers :data:`ENV_ID` (``caril/Driving-v0``) with
gymnasium; importing :mod:`caril_policy.sim.lerobot_env` registers the LeRobot env type
``caril_driving``. The names below load on first use, so importing one module of the world does not
import the others (or LeRobot).
"""

import importlib

_EXPORTS = {
    "CAMERAS": "camera",
    "BirdEyeCamera": "camera",
    "FrontCamera": "camera",
    "make_camera": "camera",
    "ENV_ID": "driving_env",
    "CarilDrivingEnv": "driving_env",
    "MAX_STEERING_ANGLE": "expert",
    "OrnsteinUhlenbeckNoise": "expert",
    "expert_steering": "expert",
    "CarilDrivingEnvConfig": "lerobot_env",
    "PALETTES": "raster",
    "road_raster": "raster",
    "ROUTE_NAMES": "roads",
    "TOWNS": "roads",
    "Route": "roads",
    "RoutePoint": "roads",
    "build_route": "roads",
    "RouteSpec": "roads",
    "route_from_spec": "roads",
    "DISTRIBUTIONS": "scenarios",
    "Scenario": "scenarios",
    "draw_scenario": "scenarios",
    "draw_scenarios": "scenarios",
    "paper_scenarios": "scenarios",
    "World": "world",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'caril_policy.sim' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"caril_policy.sim.{_EXPORTS[name]}"), name)
    globals()[name] = value
    return value
