"""The EarthRover's command ``(linear, angular)`` in [-1, 1] as the driving world's car: speed and steering angle.

The car is highway-env's kinematic bicycle (``Vehicle.step``): slip angle ``beta = atan(tan(delta) / 2)``,
yaw rate ``omega = v * sin(beta) / (L / 2)`` with ``L = Vehicle.LENGTH`` (5 m). The mapping:

* **linear** ``l`` -> speed ``v = clip(l, 0, 1) * world.speed``: full forward command is the world's speed;
  the roads are one-way and the route is tracked forward, so a reverse command stops the car (limit).
* **angular** ``a`` -> yaw rate ``omega = a * max_yaw_rate(world)``, counter-clockwise positive as on the
  rover (``keyboard_rover``'s A key, turn left, sends ``+angular``), so a positive angular command steers
  left (the world's steering angle is positive to the right). ``max_yaw_rate`` is the yaw rate of the
  full steering angle (``world.steering_range``) at the world's speed, so at full speed ``a = +-1`` is
  exactly the full steering angle. The steering angle that gives ``omega`` at ``v`` is
  ``delta = atan(2 * tan(asin(omega * L / 2 / v)))``, clipped to +-``world.steering_range``: below
  full speed a commanded yaw rate beyond what the full steering angle gives at that speed is not reached
  (limit: at half speed the reachable yaw rate is half of ``max_yaw_rate``); at ``v = 0`` the car stands
  and steering is 0 (the rover would turn in place; this car cannot).

:func:`angular_for` is the inverse (the world expert's steering angle as an angular command).
"""

from __future__ import annotations

import math

from highway_env.vehicle.kinematics import Vehicle

from caril_policy.sim.world import World

HALF_LENGTH = Vehicle.LENGTH / 2  # [m]


def yaw_rate(speed: float, steering: float) -> float:
    """Yaw rate [rad/s] of the bicycle at ``speed`` [m/s] and steering angle ``steering`` [rad] (> 0: right)."""
    return speed * math.sin(math.atan(math.tan(steering) / 2)) / HALF_LENGTH


def max_yaw_rate(world: World) -> float:
    """The yaw rate [rad/s] that angular command 1 stands for: the full steering angle at the world's speed."""
    return yaw_rate(world.speed, world.steering_range)


def speed_for(linear: float, world: World) -> float:
    """Car speed [m/s] of linear command ``linear`` (clipped to [0, 1]: no reverse)."""
    return min(max(linear, 0.0), 1.0) * world.speed


def steering_for(linear: float, angular: float, world: World) -> float:
    """Steering angle [rad, > 0: right] that turns the car at ``angular``'s yaw rate at ``linear``'s speed,
    clipped to +-``world.steering_range`` (0 when the car stands)."""
    speed = speed_for(linear, world)
    if speed <= 0.0:
        return 0.0
    omega = -min(max(angular, -1.0), 1.0) * max_yaw_rate(world)  # counter-clockwise command -> right-positive
    sine = min(max(omega * HALF_LENGTH / speed, -1.0), 1.0)
    steering = math.atan(2 * math.tan(math.asin(sine)))
    return min(max(steering, -world.steering_range), world.steering_range)


def angular_for(steering: float, speed: float, world: World) -> float:
    """The angular command (clipped to [-1, 1]) whose yaw rate the steering angle ``steering`` gives at ``speed``."""
    value = -yaw_rate(speed, steering) / max_yaw_rate(world)
    return min(max(value, -1.0), 1.0)
