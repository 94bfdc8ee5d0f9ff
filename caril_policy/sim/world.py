"""The world's settings: one frozen, typed :class:`World` that every part builds from.

The env (:class:`~caril_policy.sim.driving_env.CarilDrivingEnv`), LeRobot's ``caril_driving`` env
config, ``caril-collect`` (which writes it into ``meta/caril.json`` as ``"world"``), the scenario
generator and ``caril-eval`` (which reads it back from the training data, as is) all take a
``World``; a change of setting is ``world.replace(name=value)``, never a renamed dict.

A policy is driven only in the world it was trained in as far as :data:`POLICY_SETTINGS` go (the steering
angle of its actions, its camera and image size): :meth:`World.differences` is the one comparison, used by
LeRobot's ``caril_driving`` env config (which refuses a mismatch unless told otherwise).

What a world does NOT hold: the road (a :class:`~caril_policy.sim.roads.RouteSpec`, from a town or a
scenario) and the episode's seed (spawn offset and disturbance are drawn from it at reset).
"""

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Any

IMAGE_SIDES = (16, 1024)
MAX_SPEED = 40.0  # [m/s], highway-env's Vehicle.MAX_SPEED (tested)
# The settings a policy learnt and cannot be driven without: what its action means and what it sees.
POLICY_SETTINGS = ("steering_range", "image_size", "camera")


@dataclass(frozen=True)
class World:
    """The driving world of an episode; defaults are the CPU demo's.

    Attributes:
        image_size: Camera image (height, width) [px].
        camera: ``"front"`` (pinhole, driver's view) or ``"bev"`` (bird's-eye, heading up).
        palette: Colours of the world (``"default"``, ``"dusk"``, or a blend ``"dusk:<t>"``: see
            :func:`~caril_policy.sim.raster.palette_colors`).
        corruption: Camera degradation of every frame the policy sees (``"none"``, ``"blur:2"``, ...: see
            :mod:`caril_policy.sim.corruption`).
        speed: Constant vehicle speed [m/s].
        policy_frequency: Control steps per second [Hz]; also the dataset's fps.
        steering_range: Steering angle of action +-1 [rad] (caril-collect's automatic choice gives 30 deg).
        lane_margin: Metres beyond the lane edge before an episode ends off the lane.
        initial_offset: Max |lateral| spawn offset [m] (clipped so the car starts inside its lane).
        initial_heading: Max |heading| spawn offset [rad].
        disturbance_sigma: Ornstein-Uhlenbeck steering disturbance scale [action units / sqrt(s)]; 0: none.
        disturbance_theta: Its mean reversion [1/s].
        max_steps: Step limit of an episode; ``None``: from the route's length (see ``default_max_steps``).
    """

    image_size: tuple[int, int] = (64, 64)
    camera: str = "front"
    palette: str = "default"
    corruption: str = "none"
    speed: float = 8.0
    policy_frequency: int = 10
    steering_range: float = math.radians(30)
    lane_margin: float = 0.0
    initial_offset: float = 0.5
    initial_heading: float = 0.0
    disturbance_sigma: float = 0.0
    disturbance_theta: float = 0.15
    max_steps: int | None = None

    def __post_init__(self) -> None:
        from caril_policy.sim.camera import CAMERAS  # the renderers are only needed when a world is made
        from caril_policy.sim.corruption import parse_corruption
        from caril_policy.sim.raster import check_palette

        object.__setattr__(self, "image_size", _check_image_size(self.image_size))
        if self.camera not in CAMERAS:
            raise ValueError(f"unknown camera {self.camera!r}; valid choices: {', '.join(CAMERAS)}")
        check_palette(self.palette)
        parse_corruption(self.corruption)
        _check_positive(speed=self.speed, steering_range=self.steering_range)
        if self.speed > MAX_SPEED:
            raise ValueError(f"speed must be at most {MAX_SPEED} m/s, got {self.speed!r}")
        if not (isinstance(self.policy_frequency, Integral) and self.policy_frequency >= 1):
            raise ValueError(f"policy_frequency must be a positive integer, got {self.policy_frequency!r}")
        if self.steering_range > math.pi / 2:
            raise ValueError(f"steering_range must be at most pi/2, got {self.steering_range!r}")
        _check_non_negative(
            lane_margin=self.lane_margin,
            initial_offset=self.initial_offset,
            initial_heading=self.initial_heading,
            disturbance_sigma=self.disturbance_sigma,
            disturbance_theta=self.disturbance_theta,
        )
        if self.max_steps is not None and not (isinstance(self.max_steps, Integral) and self.max_steps >= 1):
            raise ValueError(f"max_steps must be None or a positive integer, got {self.max_steps!r}")

    def replace(self, **changes) -> "World":
        """A copy with ``changes`` (field names of :class:`World`; an unknown name is an error)."""
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise ValueError(f"unknown world setting(s) {unknown}; valid: {[f.name for f in dataclasses.fields(self)]}")
        return dataclasses.replace(self, **changes)

    def differences(self, other: "World", names: Sequence[str] = POLICY_SETTINGS) -> dict[str, tuple[Any, Any]]:
        """``{name: (self's value, other's value)}`` for each setting in ``names`` that differs (numbers
        compared with ``math.isclose``)."""
        differing = {}
        for name in names:
            mine, theirs = getattr(self, name), getattr(other, name)
            numbers = isinstance(mine, Real) and isinstance(theirs, Real)
            same = math.isclose(mine, theirs) if numbers else mine == theirs
            if not same:
                differing[name] = (mine, theirs)
        return differing

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (``image_size`` as a list)."""
        return {**dataclasses.asdict(self), "image_size": list(self.image_size)}

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "World":
        """The world :meth:`to_dict` wrote; unknown keys are an error, missing ones take the defaults."""
        values = dict(values)
        if "image_size" in values:
            values["image_size"] = tuple(values["image_size"])
        return cls().replace(**values)


def _check_image_size(image_size) -> tuple[int, int]:
    low, high = IMAGE_SIDES
    try:
        size = tuple(int(v) for v in image_size)
        valid = len(size) == 2 and all(low <= v <= high and v == w for v, w in zip(size, image_size, strict=True))
    except (TypeError, ValueError):
        valid = False
    if not valid:
        raise ValueError(f"image_size must be (height, width), two integers from {low} to {high}; got {image_size!r}")
    return size


def _check_positive(**values) -> None:
    for name, value in values.items():
        if not (isinstance(value, Real) and math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}")


def _check_non_negative(**values) -> None:
    for name, value in values.items():
        if not (isinstance(value, Real) and math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a non-negative number, got {value!r}")
