"""The expert steering law and the Ornstein-Uhlenbeck noise used for disturbances and DART-style recording."""

import math

import numpy as np
from highway_env.utils import not_zero, wrap_to_pi
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from caril_policy.sim.roads import Route

MAX_STEERING_ANGLE = ControlledVehicle.MAX_STEERING_ANGLE  # [rad]


def expert_steering(route: Route, position: np.ndarray, heading: float, speed: float, lane: int = 0) -> float:
    """Steering angle [rad] of highway-env's lane-following law for a car at this state on ``route``.

    The cascade of ``ControlledVehicle.steering_control``, with its gains: lateral P -> lateral speed
    -> heading via arcsin, plus the lane heading ``speed * TAU_PURSUIT`` ahead; heading P -> heading
    rate -> slip angle -> steering, clipped to +-``MAX_STEERING_ANGLE``. The target lane is the route
    lane holding the car (``route.locate`` from hint ``lane``: the next lane from the current lane's
    end on); the look-ahead heading is read along the route, so it runs on into the next lane.
    """
    point = route.locate(position, lane)
    future_heading = route.heading_at(point.progress + speed * ControlledVehicle.TAU_PURSUIT)
    speed = not_zero(speed)
    lateral_speed_command = -ControlledVehicle.KP_LATERAL * point.lateral
    heading_command = math.asin(min(max(lateral_speed_command / speed, -1.0), 1.0))
    heading_ref = future_heading + min(max(heading_command, -math.pi / 4), math.pi / 4)
    heading_rate_command = ControlledVehicle.KP_HEADING * wrap_to_pi(heading_ref - heading)
    slip_angle = math.asin(min(max(Vehicle.LENGTH / 2 / speed * heading_rate_command, -1.0), 1.0))
    steering = math.atan(2 * math.tan(slip_angle))
    return min(max(steering, -MAX_STEERING_ANGLE), MAX_STEERING_ANGLE)


class OrnsteinUhlenbeckNoise:
    """Mean-reverting noise ``x <- x - theta * x * dt + sigma * sqrt(dt) * N(0, 1)``, starting at 0.

    Its stationary standard deviation is ``sigma / sqrt(2 * theta)`` and its correlation time
    ``1 / theta`` seconds; ``dt`` is the time between samples [s].
    """

    def __init__(self, theta: float, sigma: float, dt: float, rng: np.random.Generator):
        if theta < 0 or sigma < 0 or dt <= 0:
            raise ValueError(f"need theta >= 0, sigma >= 0 and dt > 0, got {theta=}, {sigma=}, {dt=}")
        self.theta, self.sigma, self.dt, self.rng = theta, sigma, dt, rng
        self.value = 0.0

    def reset(self) -> None:
        self.value = 0.0

    def sample(self) -> float:
        """Advance one step and return the new value."""
        shock = self.sigma * math.sqrt(self.dt) * float(self.rng.standard_normal())
        self.value += -self.theta * self.value * self.dt + shock
        return self.value
