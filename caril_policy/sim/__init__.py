"""The driving world: routes on highway-env roads, camera renderers, the expert and the gym env.

Importing this package registers :data:`ENV_ID` (``caril/Driving-v0``) with gymnasium and the LeRobot
env type ``caril_driving``.
"""

from gymnasium.envs.registration import register, registry

from caril_policy.sim.camera import CAMERAS, BirdEyeCamera, FrontCamera, make_camera
from caril_policy.sim.driving_env import ENV_ID, CarilDrivingEnv
from caril_policy.sim.expert import MAX_STEERING_ANGLE, OrnsteinUhlenbeckNoise, expert_steering
from caril_policy.sim.lerobot_env import CarilDrivingEnvConfig
from caril_policy.sim.raster import PALETTES, road_raster
from caril_policy.sim.roads import ROUTE_NAMES, TOWNS, Route, RoutePoint, RouteSpec, build_route, route_from_spec
from caril_policy.sim.scenarios import DISTRIBUTIONS, Scenario, draw_scenario, draw_scenarios, paper_scenarios
from caril_policy.sim.world import World

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="caril_policy.sim.driving_env:CarilDrivingEnv")

__all__ = [
    "CAMERAS",
    "DISTRIBUTIONS",
    "ENV_ID",
    "MAX_STEERING_ANGLE",
    "PALETTES",
    "ROUTE_NAMES",
    "TOWNS",
    "BirdEyeCamera",
    "CarilDrivingEnv",
    "CarilDrivingEnvConfig",
    "FrontCamera",
    "OrnsteinUhlenbeckNoise",
    "Route",
    "RoutePoint",
    "RouteSpec",
    "Scenario",
    "World",
    "build_route",
    "draw_scenario",
    "draw_scenarios",
    "expert_steering",
    "make_camera",
    "paper_scenarios",
    "road_raster",
    "route_from_spec",
]
