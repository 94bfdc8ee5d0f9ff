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
from caril_policy.sim.roads import ROUTE_NAMES, TOWNS, Route, RoutePoint, build_route

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="caril_policy.sim.driving_env:CarilDrivingEnv")

__all__ = [
    "CAMERAS",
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
    "build_route",
    "expert_steering",
    "make_camera",
    "road_raster",
]
