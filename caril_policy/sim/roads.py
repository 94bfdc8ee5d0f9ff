"""Towns and routes: chains of highway-env ``StraightLane`` / ``CircularLane`` edges in a ``RoadNetwork``.

Frame: highway-env's screen frame (x right, y down). Headings grow clockwise on screen, so a right turn
is a clockwise ``CircularLane``, positive steering turns right and positive lateral offsets are to the
driver's right.

Every route starts at the spawn point (100, 100) with heading 30 deg (away from the axes, so that
similaritymeasures' curve-length metric is defined). A 20 m straight lead-in before the spawn and a
40 m straight run-out after the goal are part of the road (drawn and tracked) but not of the route:
route progress is 0 at the spawn and ``route.length`` at the goal.

Each edge carries two lanes of the town's lane width: the route lane (id 0, line types
``(STRIPED, CONTINUOUS)``) and a neighbour lane (id 1, ``(CONTINUOUS, NONE)``) on its left. The camera
therefore sees a solid edge line on the right of the car's lane and a dashed line on its left, with a
second lane and another solid edge line beyond it.

Route geometry (S = straight [m], L / R = left / right turn of radius [m] through [deg]):

======  ===========  =================================================================  ========
town    lane width   route                                                              length
======  ===========  =================================================================  ========
town_a  3.5 m        straight: S160                                                     160.0 m
                     one_turn: S50 R(30, 90) S50                                        147.1 m
                     two_turn: S40 L(35, 90) S40 R(30, 90) S40                          222.1 m
                     mixed: S20 L(40, 60) S15 R(25, 90) S15 R(50, 45) L(30, 100) S15    310.4 m
                     L(20, 60) R(35, 60) S15
town_b  3.0 m        straight: S180                                                     180.0 m
                     one_turn: S45 L(25, 90) S60                                        144.3 m
                     two_turn: S35 R(22, 90) S50 L(28, 90) S35                          198.5 m
                     mixed: S20 R(25, 70) S10 L(18, 80) S20 L(45, 50) R(30, 110) S15    281.0 m
                     R(20, 60) L(35, 45) S15
town_c  3.25 m       straight: S140                                                     140.0 m
                     one_turn: S50 R(18, 90) S60                                        138.3 m
                     two_turn: S40 L(45, 90) S30 R(16, 90) S40                          205.8 m
                     mixed: S20 L(16, 70) S15 R(50, 60) S10 R(22, 90) L(28, 120) S20    276.5 m
                     L(60, 30) S15
======  ===========  =================================================================  ========

town_a (wide lanes, gentle curves) plays the paper's training town, town_b (narrow lanes, tighter
curves) its test town, town_c (tightest and widest curves, middle lane width) is held out.
"""

import bisect
import functools
import itertools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, StraightLane
from highway_env.road.road import LaneIndex, RoadNetwork

SPAWN_POSITION = (100.0, 100.0)
SPAWN_HEADING = math.radians(30.0)
LEAD_IN = 20.0
RUN_OUT = 40.0
ROUTE_LANE_ID = 0
ROUTE_LINES = (LineType.STRIPED, LineType.CONTINUOUS)
NEIGHBOUR_LINES = (LineType.CONTINUOUS, LineType.NONE)


@dataclass(frozen=True)
class Straight:
    length: float


@dataclass(frozen=True)
class Turn:
    direction: str  # "left" or "right"
    radius: float
    degrees: float


Segment = Straight | Turn


def _s(length: float) -> Straight:
    return Straight(length)


def _l(radius: float, degrees: float) -> Turn:
    return Turn("left", radius, degrees)


def _r(radius: float, degrees: float) -> Turn:
    return Turn("right", radius, degrees)


@dataclass(frozen=True)
class Town:
    lane_width: float
    routes: dict[str, tuple[Segment, ...]]


@dataclass(frozen=True)
class RouteSpec:
    """What a road is made of: a name, the lane width and the segments after the spawn (hashable, so
    built routes and rasters are cached per spec). ``town`` names where it comes from: a town, or a
    scenario distribution (see :mod:`caril_policy.sim.scenarios`)."""

    town: str
    name: str
    lane_width: float
    segments: tuple[Segment, ...]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lane_width) and self.lane_width > 0):
            raise ValueError(f"lane_width must be a positive number, got {self.lane_width!r}")
        if not self.segments:
            raise ValueError("a route needs at least one segment")
        for segment in self.segments:
            if isinstance(segment, Straight):
                valid = segment.length > 0
            else:
                valid = segment.direction in ("left", "right") and segment.radius > 0 and 0 < segment.degrees < 360
            if not valid:
                raise ValueError(f"invalid segment {segment!r}")

    def describe(self) -> str:
        """The segments as text: ``S40 L(35, 90) S40`` (S = straight [m], L / R = turn (radius [m], deg))."""
        return " ".join(
            f"S{s.length:g}" if isinstance(s, Straight) else f"{s.direction[0].upper()}({s.radius:g}, {s.degrees:g})"
            for s in self.segments
        )


ROUTE_NAMES = ("straight", "one_turn", "two_turn", "mixed")

TOWNS: dict[str, Town] = {
    "town_a": Town(
        lane_width=3.5,
        routes={
            "straight": (_s(160),),
            "one_turn": (_s(50), _r(30, 90), _s(50)),
            "two_turn": (_s(40), _l(35, 90), _s(40), _r(30, 90), _s(40)),
            "mixed": (
                *(_s(20), _l(40, 60), _s(15), _r(25, 90), _s(15), _r(50, 45), _l(30, 100)),
                *(_s(15), _l(20, 60), _r(35, 60), _s(15)),
            ),
        },
    ),
    "town_b": Town(
        lane_width=3.0,
        routes={
            "straight": (_s(180),),
            "one_turn": (_s(45), _l(25, 90), _s(60)),
            "two_turn": (_s(35), _r(22, 90), _s(50), _l(28, 90), _s(35)),
            "mixed": (
                *(_s(20), _r(25, 70), _s(10), _l(18, 80), _s(20), _l(45, 50), _r(30, 110)),
                *(_s(15), _r(20, 60), _l(35, 45), _s(15)),
            ),
        },
    ),
    "town_c": Town(
        lane_width=3.25,
        routes={
            "straight": (_s(140),),
            "one_turn": (_s(50), _r(18, 90), _s(60)),
            "two_turn": (_s(40), _l(45, 90), _s(30), _r(16, 90), _s(40)),
            "mixed": (
                *(_s(20), _l(16, 70), _s(15), _r(50, 60), _s(10), _r(22, 90), _l(28, 120)),
                *(_s(20), _l(60, 30), _s(15)),
            ),
        },
    ),
}


class RoutePoint(NamedTuple):
    """Where a position lies on a route."""

    lane: int  # index into ``Route.lanes``
    longitudinal: float  # along that lane [m]
    lateral: float  # signed offset from the lane centre, > 0 to the driver's right [m]
    progress: float  # along the route from the spawn [m]


CENTRE_LINE_SPACING = 0.5  # [m]


@dataclass(frozen=True, eq=False)
class Route:
    """A lane sequence through a road network; progress is 0 at the spawn and ``length`` at the goal."""

    spec: RouteSpec
    town: str
    name: str
    lane_width: float
    network: RoadNetwork
    lane_indices: tuple[LaneIndex, ...]
    lanes: tuple[AbstractLane, ...]
    starts: tuple[float, ...]  # progress at each lane's start (the lead-in starts at -LEAD_IN)
    length: float

    def lane_at(self, progress: float) -> tuple[int, float]:
        """Index of the lane holding ``progress`` and the longitudinal coordinate on it."""
        i = min(max(bisect.bisect_right(self.starts, progress) - 1, 0), len(self.lanes) - 1)
        return i, progress - self.starts[i]

    def position(self, progress: float, lateral: float = 0.0) -> np.ndarray:
        i, s = self.lane_at(progress)
        return self.lanes[i].position(s, lateral)

    def heading_at(self, progress: float) -> float:
        i, s = self.lane_at(progress)
        return float(self.lanes[i].heading_at(s))

    def locate(self, position: np.ndarray, lane: int = 0) -> RoutePoint:
        """Project ``position`` on the route, starting at lane ``lane`` and moving to the next lane
        (or back) while the point lies beyond that lane's end (or before its start)."""
        last = len(self.lanes) - 1
        s, r = self.lanes[lane].local_coordinates(position)
        while s >= self.lanes[lane].length and lane < last:
            lane += 1
            s, r = self.lanes[lane].local_coordinates(position)
        while s < 0 and lane > 0:
            lane -= 1
            s, r = self.lanes[lane].local_coordinates(position)
        return RoutePoint(lane, float(s), float(r), self.starts[lane] + float(s))

    @functools.cached_property
    def centre_line(self) -> np.ndarray:
        """(M, 2) read-only lane-centre points at most ``CENTRE_LINE_SPACING`` apart, from the spawn
        (progress 0) to the goal, both included; computed once per route."""
        count = max(math.ceil(self.length / CENTRE_LINE_SPACING), 1) + 1
        points = np.array([self.position(p) for p in np.linspace(0.0, self.length, count)])
        points.flags.writeable = False
        return points


def _add_edge(network: RoadNetwork, nodes: tuple[str, str], lane: AbstractLane, neighbour: AbstractLane):
    """Add the route lane (id ``ROUTE_LANE_ID`` = 0) and its left neighbour (id 1) between ``nodes``."""
    network.add_lane(*nodes, lane)
    network.add_lane(*nodes, neighbour)


def _straight(start: np.ndarray, heading: float, length: float, width: float):
    direction = np.array([math.cos(heading), math.sin(heading)])
    left = np.array([direction[1], -direction[0]]) * width
    end = start + length * direction
    lane = StraightLane(start, end, width=width, line_types=ROUTE_LINES)
    neighbour = StraightLane(start + left, end + left, width=width, line_types=NEIGHBOUR_LINES)
    return lane, neighbour


def _turn(start: np.ndarray, heading: float, turn: Turn, width: float):
    clockwise = turn.direction == "right"
    sign = 1 if clockwise else -1
    start_phase = heading - sign * math.pi / 2
    center = start - turn.radius * np.array([math.cos(start_phase), math.sin(start_phase)])
    end_phase = start_phase + sign * math.radians(turn.degrees)
    lane = CircularLane(center, turn.radius, start_phase, end_phase, clockwise, width, list(ROUTE_LINES))
    neighbour_radius = turn.radius + sign * width
    neighbour = CircularLane(center, neighbour_radius, start_phase, end_phase, clockwise, width, list(NEIGHBOUR_LINES))
    return lane, neighbour


def _check_choice(kind: str, value: str, choices) -> None:
    if value not in choices:
        raise ValueError(f"unknown {kind} {value!r}; valid choices: {', '.join(choices)}")


def check_town_and_route(town: str, route: str) -> None:
    """Raise a ValueError naming the valid choices for an unknown town or route."""
    _check_choice("town", town, tuple(TOWNS))
    _check_choice("route", route, ROUTE_NAMES)


def town_route(town: str = "town_a", route: str = "two_turn") -> RouteSpec:
    """The spec of the route ``route`` of ``town``."""
    check_town_and_route(town, route)
    return RouteSpec(town, route, TOWNS[town].lane_width, TOWNS[town].routes[route])


def build_route(town: str = "town_a", route: str = "two_turn") -> Route:
    """The route ``route`` of ``town`` (built once per process; treat it as read-only)."""
    return route_from_spec(town_route(town, route))


@functools.lru_cache(maxsize=64)
def route_from_spec(spec: RouteSpec) -> Route:
    """The road of ``spec`` (built once per process and spec while in the cache; treat it as read-only)."""
    width = spec.lane_width
    segments = (Straight(LEAD_IN), *spec.segments, Straight(RUN_OUT))
    network = RoadNetwork()
    position = np.array(SPAWN_POSITION) - LEAD_IN * np.array([math.cos(SPAWN_HEADING), math.sin(SPAWN_HEADING)])
    heading = SPAWN_HEADING
    nodes = ["start", "spawn", *(f"n{i}" for i in range(1, len(segments) - 2)), "goal", "end"]
    lanes, indices, starts = [], [], []
    progress = -LEAD_IN
    for segment, edge in zip(segments, itertools.pairwise(nodes), strict=True):
        if isinstance(segment, Straight):
            lane, neighbour = _straight(position, heading, segment.length, width)
        else:
            lane, neighbour = _turn(position, heading, segment, width)
        _add_edge(network, edge, lane, neighbour)
        lanes.append(lane)
        indices.append((*edge, ROUTE_LANE_ID))
        starts.append(progress)
        progress += lane.length
        position = lane.position(lane.length, 0.0)
        heading = lane.heading_at(lane.length)
    return Route(
        spec=spec,
        town=spec.town,
        name=spec.name,
        lane_width=width,
        network=network,
        lane_indices=tuple(indices),
        lanes=tuple(lanes),
        starts=tuple(starts),
        length=progress - RUN_OUT,
    )
