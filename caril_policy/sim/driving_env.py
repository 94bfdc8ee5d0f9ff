"""``CarilDrivingEnv``: one car following a route at constant speed, steering from a camera image.

* Action ``Box(-1, 1, (1,))``: applied steering angle ``clip(action + disturbance, -1, 1) *
  steering_range`` on a plain highway-env ``Vehicle`` (kinematic bicycle) at constant ``speed``,
  integrated at ``SIMULATION_FREQUENCY`` Hz with the action held over the control step. The
  disturbance is an Ornstein-Uhlenbeck process (``disturbance_theta``, ``disturbance_sigma``,
  ``dt = 1 / policy_frequency``) drawn from a generator seeded at reset, so a seed fixes it whatever
  the policy does; it is 0 when ``disturbance_sigma`` is 0.
* Observation ``{"pixels": {camera: (H, W, 3) uint8}}`` (see :mod:`caril_policy.sim.camera`).
* Reward: metres of route progress made this step.
* Termination: goal reached (progress >= route length) or off the lane, i.e. ``|lateral offset| >
  lane_width / 2 + lane_margin`` at the car centre; truncation at ``max_steps``.
* Spawn: at route progress 0, lateral offset uniform in +-``initial_offset`` (bound clipped so the
  whole car starts inside its lane), heading offset uniform in +-``initial_heading``.

``info`` (reset and every step): ``position`` (x, y) [m], ``heading`` [rad, wrapped],
``lateral_offset`` [m, > 0 right of the lane centre], ``heading_error`` [rad, car minus lane],
``progress`` [m from the spawn], ``progress_fraction``, ``goal_reached``, ``off_road``, ``is_success``
(goal reached on the lane), ``expert_steering`` [rad] and ``expert_action`` (its action-unit label,
clipped to [-1, 1]) for the returned observation, ``applied_action`` (NaN at reset) and
``disturbance`` (0 at reset).

``render()`` (render_mode "rgb_array"): a (240, 480, 3) frame, the front camera beside the
bird's-eye view with the car, for videos.
"""

import math
from typing import ClassVar

import cv2
import gymnasium as gym
import numpy as np
from gymnasium import spaces
from highway_env.road.road import Road
from highway_env.utils import wrap_to_pi
from highway_env.vehicle.kinematics import Vehicle

from caril_policy.sim.camera import BirdEyeCamera, FrontCamera, make_camera
from caril_policy.sim.corruption import NONE as NO_CORRUPTION
from caril_policy.sim.corruption import Corruption, make_corruption
from caril_policy.sim.expert import OrnsteinUhlenbeckNoise, expert_steering
from caril_policy.sim.roads import Route, RouteSpec, route_from_spec, town_route
from caril_policy.sim.world import MAX_SPEED, World

ENV_ID = "caril/Driving-v0"
SIMULATION_FREQUENCY = 20  # [Hz]
RENDER_SIZE = (240, 240)  # each half of render()'s frame
MAX_STEPS_SLACK = 1.5  # default max_steps: this times the steps the route takes at full speed, plus 20


class RouteVehicle(Vehicle):
    """A plain kinematic ``Vehicle`` whose lane is tracked along its route.

    ``on_state_update`` follows the route's lane sequence (``route_point``, ``lane_index``, ``lane``)
    instead of searching the whole network for the closest lane.
    """

    def __init__(self, road: Road, route: Route, position: np.ndarray, heading: float, speed: float):
        super().__init__(road, position, heading, speed)
        self.route = route
        self.route_point = route.locate(self.position)
        self._set_lane()

    def on_state_update(self) -> None:
        self.route_point = self.route.locate(self.position, self.route_point.lane)
        self._set_lane()

    def _set_lane(self) -> None:
        self.lane_index = self.route.lane_indices[self.route_point.lane]
        self.lane = self.route.lanes[self.route_point.lane]


def default_max_steps(route_length: float, speed: float, policy_frequency: int) -> int:
    """The time limit when none is given: the route's steps at full speed times MAX_STEPS_SLACK, plus 20."""
    return math.ceil(MAX_STEPS_SLACK * route_length * policy_frequency / speed) + 20


class CarilDrivingEnv(gym.Env):
    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        town: str = "town_a",
        route: str | RouteSpec = "two_turn",
        world: World | None = None,
        render_mode: str | None = None,
        **settings,
    ):
        """``route``: a route name of ``town``, or a :class:`RouteSpec` (a scenario's road; ``town`` is
        then ignored). ``world`` (default ``World()``) with ``settings`` (field names of
        :class:`World`) replaced."""
        spec = route if isinstance(route, RouteSpec) else town_route(town, route)
        world = (world or World()).replace(**settings)
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"unknown render_mode {render_mode!r}; valid choices: None, rgb_array")

        cv2.setNumThreads(1)  # threads buy nothing for these small warps and oversubscribe parallel workers
        self.world = world
        self.town, self.route_name, self.palette, self.camera_name = spec.town, spec.name, world.palette, world.camera
        self.image_size = world.image_size
        self.speed = float(world.speed)
        self.policy_frequency = int(world.policy_frequency)
        self.steering_range = float(world.steering_range)
        self.lane_margin = float(world.lane_margin)
        self.initial_offset = float(world.initial_offset)
        self.initial_heading = float(world.initial_heading)
        self.disturbance_sigma = float(world.disturbance_sigma)
        self.disturbance_theta = float(world.disturbance_theta)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": self.policy_frequency}

        self.route = route_from_spec(spec)
        self._substeps = max(1, round(SIMULATION_FREQUENCY / self.policy_frequency))
        self._dt = 1.0 / (self.policy_frequency * self._substeps)
        self.max_steps = int(world.max_steps or default_max_steps(self.route.length, self.speed, self.policy_frequency))
        self.camera = make_camera(world.camera, spec, world.palette, world.image_size)
        self._corrupts = world.corruption != NO_CORRUPTION  # draws its generator at reset only then
        self.corruption: Corruption | None = None
        self._video_cameras: tuple[FrontCamera, BirdEyeCamera] | None = None
        self.road = Road(network=self.route.network)

        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        image_space = spaces.Box(0, 255, (*world.image_size, 3), np.uint8)
        self.observation_space = spaces.Dict({"pixels": spaces.Dict({world.camera: image_space})})
        self.vehicle: RouteVehicle | None = None
        self.disturbance: OrnsteinUhlenbeckNoise | None = None
        self._steps = 0

    @property
    def route_length(self) -> float:
        """Metres from the spawn to the goal along the lane centre."""
        return self.route.length

    def reference_path(self) -> np.ndarray:
        """(M, 2) lane-centre points at most 0.5 m apart, from the spawn's lane-centre point to the goal."""
        return self.route.centre_line.copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; ``options`` is accepted and unused."""
        super().reset(seed=seed)
        inside = max((self.route.lane_width - Vehicle.WIDTH) / 2, 0.0)
        bound = min(self.initial_offset, inside)
        offset = self.np_random.uniform(-bound, bound)
        heading = self.route.heading_at(0.0) + self.np_random.uniform(-self.initial_heading, self.initial_heading)
        disturbance_rng = np.random.default_rng(self.np_random.integers(2**63))
        self.disturbance = OrnsteinUhlenbeckNoise(
            self.disturbance_theta, self.disturbance_sigma, 1.0 / self.policy_frequency, disturbance_rng
        )
        corruption_rng = np.random.default_rng(self.np_random.integers(2**63)) if self._corrupts else None
        self.corruption = make_corruption(self.world.corruption, self.image_size, corruption_rng)
        self.vehicle = RouteVehicle(self.road, self.route, self.route.position(0.0, offset), heading, self.speed)
        self.road.vehicles = [self.vehicle]
        self._steps = 0
        return self._observe(), self._info(applied_action=math.nan, disturbance=0.0)

    def set_speed(self, speed: float) -> None:
        """Drive the next steps at ``speed`` [m/s], from 0 to the world's MAX_SPEED, instead of the world's
        constant speed (the rover SDK server's linear command); a reset restores the world's speed."""
        if not (math.isfinite(speed) and 0.0 <= speed <= MAX_SPEED):
            raise ValueError(f"speed must be in [0, {MAX_SPEED}] m/s, got {speed!r}")
        self.vehicle.speed = float(speed)

    def step(self, action):
        reward, terminated, truncated, info = self._simulate(action)
        return self._observe(), reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        if self._video_cameras is None:
            self._video_cameras = (
                make_camera("front", self.route.spec, self.palette, RENDER_SIZE),
                make_camera("bev", self.route.spec, self.palette, RENDER_SIZE),
            )
        position, heading = self.vehicle.position, self.vehicle.heading
        return np.concatenate([camera.render(position, heading) for camera in self._video_cameras], axis=1)

    def _simulate(self, action) -> tuple[float, bool, bool, dict]:
        """``step`` without the observation: apply the action, integrate, and report."""
        values = np.asarray(action, dtype=np.float64).reshape(-1)
        if values.shape != (1,) or not np.isfinite(values[0]):
            raise ValueError(f"action must be one finite steering value, got {action!r}")
        disturbance = self.disturbance.sample()
        applied = min(max(float(values[0]) + disturbance, -1.0), 1.0)
        previous = self.vehicle.route_point.progress
        self.vehicle.act({"steering": applied * self.steering_range, "acceleration": 0.0})
        for _ in range(self._substeps):
            self.vehicle.step(self._dt)
        self._steps += 1
        info = self._info(applied_action=applied, disturbance=disturbance)
        terminated = info["goal_reached"] or info["off_road"]
        truncated = not terminated and self._steps >= self.max_steps
        return self.vehicle.route_point.progress - previous, terminated, truncated, info

    def _observe(self) -> dict:
        image = self.camera.render(self.vehicle.position, self.vehicle.heading)
        if self.corruption is not None:
            image = self.corruption(image)
        return {"pixels": {self.camera_name: image}}

    def _info(self, applied_action: float, disturbance: float) -> dict:
        vehicle, point = self.vehicle, self.vehicle.route_point
        goal_reached = point.progress >= self.route.length
        off_road = abs(point.lateral) > self.route.lane_width / 2 + self.lane_margin
        expert = expert_steering(self.route, vehicle.position, vehicle.heading, vehicle.speed, point.lane)
        return {
            "position": vehicle.position.copy(),
            "heading": float(wrap_to_pi(vehicle.heading)),
            "lateral_offset": point.lateral,
            "heading_error": float(wrap_to_pi(vehicle.heading - vehicle.lane.heading_at(point.longitudinal))),
            "progress": point.progress,
            "progress_fraction": min(max(point.progress / self.route.length, 0.0), 1.0),
            "goal_reached": goal_reached,
            "off_road": off_road,
            "is_success": goal_reached and not off_road,
            "expert_steering": expert,
            "expert_action": min(max(expert / self.steering_range, -1.0), 1.0),
            "applied_action": applied_action,
            "disturbance": disturbance,
        }


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point=f"{__name__}:CarilDrivingEnv")
