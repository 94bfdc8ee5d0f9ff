"""The driving world behind the rover SDK server: one car driving road after road, one step per command.

Time: the world advances one control step (``1 / world.policy_frequency`` seconds of simulated time) per
``POST /control``, never by wall time. LeRobot's loops (``lerobot-record``, ``lerobot-rollout``) read the
cameras and telemetry, then send one command per tick, so every frame they store shows the state the
command was chosen in and the simulated time runs at the loop's rate whatever the machine's speed (a slow
tick is a slow wall clock, not a skipped sim step). Run the server with ``--fps`` equal to the loop's fps
(``--dataset.fps`` / ``--fps``), so that a recorded frame interval is one sim step.

Roads: episode after episode, from a scenario distribution (``draw_scenario(name, i, seed, stream)``) or
cycling through towns x routes (seeds from ``caril_policy.data.dart.episode_seed``), as ``caril-collect``
draws them. An episode ends at the goal, off the lane (a departure) or at the step limit; the next one
starts at once, so the car is always driving.

Log: JSON lines, one record a step (pose, commands, speed, steering, lateral offset, progress, off-road)
and one at each episode's start and end (outcome ``goal``, ``departure`` or ``time_limit``), flushed as
written; :mod:`caril_policy.rover.score` scores a run from it.
"""

from __future__ import annotations

import itertools
import json
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import IO, Any

import cv2
import numpy as np
from highway_env.utils import wrap_to_pi

from caril_policy.data.collect.dart import episode_seed
from caril_policy.rover import kinematics
from caril_policy.sim.camera import make_camera
from caril_policy.sim.driving_env import CarilDrivingEnv
from caril_policy.sim.expert import expert_steering
from caril_policy.sim.roads import RouteSpec, town_route
from caril_policy.sim.scenarios import draw_scenario
from caril_policy.sim.world import World

EARTH_RADIUS = 6_371_000.0  # [m]
GPS_ORIGIN = (0.0, 0.0)  # (latitude, longitude) [deg] of the world's (0, 0): simulated, not a place
JPEG_QUALITY = 90
WHEEL_RADIUS = 0.06  # [m], for the simulated wheel rpms
GRAVITY = 9.81  # [m/s^2]
EXPERT_LOOKAHEAD = 12.0  # [m] of road ahead the expert slows down for
MIN_EXPERT_LINEAR = 0.3


@dataclass(frozen=True)
class Roads:
    """Which roads the world drives, as caril-collect picks them: ``scenarios`` (a distribution's name) or
    ``towns`` x ``routes``; ``seed`` and ``stream`` (``record``, ``eval``) fix every road and episode seed."""

    scenarios: str | None = None
    towns: tuple[str, ...] = ("town_a", "town_b")
    routes: tuple[str, ...] = ("mixed", "straight", "one_turn", "two_turn")
    seed: int = 0
    stream: str = "record"

    def episodes(self) -> Iterator[tuple[str, RouteSpec, int]]:
        """Endless ``(name, road, episode seed)``."""
        for index in itertools.count():
            if self.scenarios is not None:
                scenario = draw_scenario(self.scenarios, index, self.seed, self.stream)
                yield scenario.key, scenario.route, scenario.seed
                continue
            pairs = [(town, route) for town in self.towns for route in self.routes]
            town, route = pairs[index % len(pairs)]
            repeat = index // len(pairs)
            seed = episode_seed(self.seed, town, route, repeat, self.stream)
            yield f"{town}/{route}/{repeat}", town_route(town, route), seed

    def to_dict(self) -> dict[str, Any]:
        return {
            "scenarios": self.scenarios,
            "towns": list(self.towns),
            "routes": list(self.routes),
            "seed": self.seed,
            "stream": self.stream,
        }


def expert_linear(env: CarilDrivingEnv, lateral_accel: float) -> float:
    """The expert's linear command: full speed, slowed so the sharpest curve within ``EXPERT_LOOKAHEAD`` metres
    is taken at ``lateral_accel`` [m/s^2] at most (``v = sqrt(a / curvature)``), never below ``MIN_EXPERT_LINEAR``;
    ``lateral_accel`` 0: always full speed."""
    if lateral_accel <= 0:
        return 1.0
    progress, route = env.vehicle.route_point.progress, env.route
    stations = progress + np.arange(0.0, EXPERT_LOOKAHEAD + 1e-9, 2.0)
    headings = [route.heading_at(min(s, route.length)) for s in stations]
    curvature = max(abs(float(wrap_to_pi(b - a))) / 2.0 for a, b in itertools.pairwise(headings))
    if curvature <= 1e-9:
        return 1.0
    speed = math.sqrt(lateral_accel / curvature)
    return min(max(speed / env.world.speed, MIN_EXPERT_LINEAR), 1.0)


class RoverWorld:
    """The world one rover drives in; thread-safe (one lock), as the HTTP server calls it from its threads."""

    def __init__(self, world: World, roads: Roads, log: IO[str] | None = None, expert_lateral_accel: float = 2.0):
        self.world, self.roads, self.log = world, roads, log
        self.expert_lateral_accel = expert_lateral_accel
        self._lock = threading.Lock()
        self._episodes = roads.episodes()
        self.episode = -1
        self.steps = 0  # control steps since the server started
        self.lamp = 0
        self._write(
            event="start",
            world=world.to_dict(),
            roads=roads.to_dict(),
            expert_lateral_accel=expert_lateral_accel,
            max_yaw_rate=kinematics.max_yaw_rate(world),
        )
        self._start_episode()

    # -- the SDK's readings ------------------------------------------------------------------------

    def front_jpeg(self) -> bytes:
        """The front camera as a JPEG of BGR pixels (what the SDK serves), from the last step's frame."""
        with self._lock:
            if self._front_jpeg is None:
                self._front_jpeg = _jpeg(self._front)
            return self._front_jpeg

    def rear_jpeg(self) -> bytes:
        """The rear camera: the same camera turned round (the road behind the car), rendered on demand."""
        with self._lock:
            if self._rear_jpeg is None:
                vehicle = self.env.vehicle
                self._rear_jpeg = _jpeg(self._rear_camera.render(vehicle.position, vehicle.heading + math.pi))
            return self._rear_jpeg

    def telemetry(self) -> dict[str, Any]:
        """``GET /data``: the SDK's fields, from the car's pose (see the server's docs for units)."""
        with self._lock:
            vehicle, now = self.env.vehicle, time.time()
            x, y = (float(v) for v in vehicle.position)
            latitude = GPS_ORIGIN[0] + math.degrees(-y / EARTH_RADIUS)  # the world's y points south
            longitude = GPS_ORIGIN[1] + math.degrees(x / (EARTH_RADIUS * math.cos(math.radians(GPS_ORIGIN[0]))))
            compass = (90.0 + math.degrees(vehicle.heading)) % 360.0  # heading 0 = east, clockwise
            speed = float(vehicle.speed)
            yaw_rate = -kinematics.yaw_rate(speed, self._steering)  # counter-clockwise positive [rad/s]
            rpm = speed / (2 * math.pi * WHEEL_RADIUS) * 60.0
            return {
                "battery": 100,
                "signal_level": 5,
                "orientation": round(compass, 3),
                "lamp": self.lamp,
                "speed": speed,
                "gps_signal": 100.0,
                "latitude": latitude,
                "longitude": longitude,
                "vibration": 0.0,
                "timestamp": now,
                "accels": [[0.0, speed * yaw_rate, GRAVITY, now]],
                "gyros": [[0.0, 0.0, math.degrees(yaw_rate), now]],
                "mags": [],
                "rpms": [[rpm, rpm, rpm, rpm, now]],
            }

    def expert(self) -> dict[str, Any]:
        """The world expert's command at the current state, in the robot's action format."""
        with self._lock:
            vehicle = self.env.vehicle
            linear = expert_linear(self.env, self.expert_lateral_accel)
            speed = kinematics.speed_for(linear, self.world)
            steering = expert_steering(
                self.env.route, vehicle.position, vehicle.heading, speed, vehicle.route_point.lane
            )
            return {
                "linear_velocity": linear,
                "angular_velocity": kinematics.angular_for(steering, speed, self.world),
                "episode": self.episode,
                "step": self.steps,
            }

    def state(self) -> dict[str, Any]:
        """Where the car is (for tests and people): episode, road, steps, pose, lane offset, progress."""
        with self._lock:
            return {"episode": self.episode, "road": self.road, "steps": self.steps, **self._pose()}

    # -- the command -------------------------------------------------------------------------------

    def control(self, linear: float, angular: float, lamp: int = 0) -> dict[str, Any]:
        """Apply one command (each clipped to [-1, 1]) for one control step; start the next road when the
        episode ends. Returns the step's pose."""
        linear, angular = (min(max(float(v), -1.0), 1.0) for v in (linear, angular))
        with self._lock:
            self.lamp = int(bool(lamp))
            steering = kinematics.steering_for(linear, angular, self.world)
            self.env.set_speed(kinematics.speed_for(linear, self.world))
            observation, _, terminated, truncated, info = self.env.step([steering / self.world.steering_range])
            self._steering = info["applied_action"] * self.world.steering_range  # with the world's disturbance
            self._show(observation)
            self.steps += 1
            self._episode_steps += 1
            self._max_offset = max(self._max_offset, abs(info["lateral_offset"]))
            pose = self._pose()
            self._write(
                event="step",
                episode=self.episode,
                step=self._episode_steps,
                linear=linear,
                angular=angular,
                steering=self._steering,
                **pose,
            )
            if terminated or truncated:
                outcome = "goal" if info["is_success"] else "departure" if info["off_road"] else "time_limit"
                self._write(
                    event="end",
                    episode=self.episode,
                    road=self.road,
                    outcome=outcome,
                    steps=self._episode_steps,
                    progress_fraction=info["progress_fraction"],
                    max_abs_lateral_offset=self._max_offset,
                )
                self._start_episode()
            return pose

    # -- internals ---------------------------------------------------------------------------------

    def _start_episode(self) -> None:
        self.road, spec, seed = next(self._episodes)
        self.episode += 1
        self.env = CarilDrivingEnv(route=spec, world=self.world)
        observation, info = self.env.reset(seed=seed)
        self._rear_camera = make_camera(self.world.camera, spec, self.world.palette, self.world.image_size)
        self._steering, self._episode_steps, self._max_offset = 0.0, 0, abs(info["lateral_offset"])
        self._show(observation)
        self._write(
            event="episode",
            episode=self.episode,
            road=self.road,
            route=spec.describe(),
            seed=seed,
            length_m=self.env.route_length,
            max_steps=self.env.max_steps,
            **self._pose(),
        )

    def _show(self, observation: dict) -> None:
        self._front = observation["pixels"][self.world.camera]
        self._front_jpeg = self._rear_jpeg = None

    def _pose(self) -> dict[str, Any]:
        vehicle, point, env = self.env.vehicle, self.env.vehicle.route_point, self.env
        return {
            "x": float(vehicle.position[0]),
            "y": float(vehicle.position[1]),
            "heading": float(wrap_to_pi(vehicle.heading)),
            "speed": float(vehicle.speed),
            "lateral_offset": float(point.lateral),
            "progress": float(point.progress),
            "progress_fraction": min(max(point.progress / self.env.route_length, 0.0), 1.0),
            "off_road": abs(point.lateral) > env.route.lane_width / 2 + env.lane_margin,  # the env's rule
        }

    def _write(self, **record) -> None:
        if self.log is not None:
            self.log.write(json.dumps(record) + "\n")
            self.log.flush()


def _jpeg(rgb: np.ndarray) -> bytes:
    ok, buffer = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError("JPEG encoding of a camera frame failed")
    return buffer.tobytes()
