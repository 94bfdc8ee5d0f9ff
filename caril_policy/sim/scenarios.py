"""Scenarios: a road, drawn from a named distribution, and the seed of the episode driven on it.

:func:`draw_scenario` turns (distribution, index, base seed, stream) into a :class:`Scenario`,
deterministically: a route of straights and arcs (turn count, directions, radii, arc angles, straight
lengths) and a lane width drawn from the distribution's ranges, and the episode seed from which the
env draws the spawn offset and the disturbance sequence at reset. The stream (:data:`STREAMS`) keeps
recording (``"record"``), tuning (``"tune"``), data aggregation (``"adapt"``) and evaluation (``"eval"``)
scenarios apart, so a test scenario is never a recorded one, what is chosen by driving the tune stream (a
correction rule, a threshold) is never chosen on the scenarios it is then evaluated on, and the roads
caril-dagger labels are never the ones it evaluates on.

Distributions (uniform draws; S = straight [m], turns as (radius [m], arc [deg])):

==========  ==========  =====  ===========  ==========  ============  ====================================
name        lane width  turns  radius       arc         straights     meaning
==========  ==========  =====  ===========  ==========  ============  ====================================
train       3.0-3.5 m   1-3    20-50 m      45-110 deg  15-35 m       what towns a/b cover; recorded
held_out    3.5-4.0 m   2-3    14-19 m      60-120 deg  10-30 m       tighter, wider, shorter: never recorded
==========  ==========  =====  ===========  ==========  ============  ====================================

Every route starts with a straight of 15-30 m, alternates turn and straight, and ends with a straight.
A turn's direction is a fair coin, flipped when keeping it would turn the road by more than 150 deg in
all (so a road never crosses itself). A 14 m radius needs about 20 deg of steering at the car's 5 m
length: the demo's 30 deg steering range keeps every held-out road drivable with room to recover.
The ``paper`` suite is not random: the three routes of one town, ``trials`` episodes each
(:func:`paper_scenarios`), as in the paper's Tables IV-VI.
"""

import zlib
from dataclasses import dataclass

import numpy as np

from caril_policy.sim.roads import RouteSpec, Straight, Turn, town_route

PAPER_ROUTES = ("straight", "one_turn", "two_turn")
TURN_COUNT_NAMES = {0: "straight", 1: "one_turn", 2: "two_turn", 3: "three_turn"}
MAX_TOTAL_TURN = 150.0  # [deg]
LEAD_STRAIGHT = (15.0, 30.0)  # [m]


@dataclass(frozen=True)
class ScenarioDistribution:
    name: str
    description: str
    lane_width: tuple[float, float]
    turns: tuple[int, int]  # inclusive
    radius: tuple[float, float]
    degrees: tuple[float, float]
    straight: tuple[float, float]


DISTRIBUTIONS: dict[str, ScenarioDistribution] = {
    d.name: d
    for d in (
        ScenarioDistribution(
            "train", "random roads like towns a and b (recorded)", (3.0, 3.5), (1, 3), (20, 50), (45, 110), (15, 35)
        ),
        ScenarioDistribution(
            "held_out",
            "tighter curves, wider lanes, shorter straights (never recorded)",
            (3.5, 4.0),
            (2, 3),
            (14, 19),
            (60, 120),
            (10, 30),
        ),
    )
}


@dataclass(frozen=True)
class Scenario:
    """One episode's road and seed. ``suite`` is the distribution's name (or ``"paper"``), ``index``
    the scenario's number in it; ``seed`` seeds the env's reset (spawn offset, disturbance)."""

    suite: str
    index: int
    seed: int
    route: RouteSpec

    @property
    def key(self) -> str:
        """A name unique within a suite's scenarios, for logs and pairing."""
        return f"{self.suite}-{self.index:04d}"

    @property
    def route_type(self) -> str:
        """The paper's route name for the paper suite, else the turn count (``two_turn``)."""
        if self.suite == "paper":
            return self.route.name
        turns = sum(isinstance(segment, Turn) for segment in self.route.segments)
        return TURN_COUNT_NAMES.get(turns, f"{turns}_turn")


def check_distribution(name: str) -> ScenarioDistribution:
    if name not in DISTRIBUTIONS:
        raise ValueError(f"unknown scenario distribution {name!r}; valid choices: {', '.join(DISTRIBUTIONS)}")
    return DISTRIBUTIONS[name]


STREAMS = {
    "record": "demonstrations (caril-collect)",
    "pilot": "the few episodes that choose the recording's steering range",
    "tune": "closed-loop choices made before the evaluation (caril-eval --scenario-stream tune)",
    "adapt": "the target distribution's roads caril-dagger's rounds drive (caril_policy.dagger.rounds)",
    "eval": "the evaluation's scenarios",
}


def _words(*parts: int | str) -> list[int]:
    return [part if isinstance(part, int) else zlib.crc32(part.encode()) for part in parts]


def draw_scenario(
    distribution: str | ScenarioDistribution, index: int, base_seed: int = 0, stream: str = "eval"
) -> Scenario:
    """Scenario ``index`` of ``distribution`` for ``base_seed`` and ``stream`` (see the module docs).

    ``distribution`` may be a changed copy of a named one (``dataclasses.replace(DISTRIBUTIONS["train"],
    radius=(15, 37.5))``, a shift axis' level): the draws follow its name, so scenario ``index`` is the same
    road with only the changed ranges' values moved (each range is drawn as low + share x width)."""
    spec = check_distribution(distribution) if isinstance(distribution, str) else distribution
    distribution = spec.name
    if index < 0 or base_seed < 0:
        raise ValueError(f"index and base_seed must be non-negative, got {index} and {base_seed}")
    if stream not in STREAMS:
        raise ValueError(f"unknown scenario stream {stream!r}; valid choices: {', '.join(STREAMS)}")
    sequence = np.random.SeedSequence(_words(base_seed, distribution, stream, index))
    geometry_seed, episode_seed = sequence.spawn(2)
    rng = np.random.default_rng(geometry_seed)
    width = round(float(rng.uniform(*spec.lane_width)), 2)
    segments: list[Straight | Turn] = [Straight(round(float(rng.uniform(*LEAD_STRAIGHT)), 1))]
    total = 0.0
    for _ in range(int(rng.integers(spec.turns[0], spec.turns[1] + 1))):
        degrees = round(float(rng.uniform(*spec.degrees)), 1)
        sign = 1 if rng.random() < 0.5 else -1
        if abs(total + sign * degrees) > MAX_TOTAL_TURN:
            sign = -sign
        total += sign * degrees
        radius = round(float(rng.uniform(*spec.radius)), 1)
        segments += [
            Turn("right" if sign > 0 else "left", radius, degrees),
            Straight(round(float(rng.uniform(*spec.straight)), 1)),
        ]
    route = RouteSpec(distribution, f"{distribution}_{index:04d}", width, tuple(segments))
    seed = int(episode_seed.generate_state(1, dtype=np.uint32)[0])
    return Scenario(distribution, index, seed, route)


def draw_scenarios(
    distribution: str | ScenarioDistribution, count: int, base_seed: int = 0, stream: str = "eval"
) -> list[Scenario]:
    """Scenarios 0 .. ``count - 1`` of ``distribution``."""
    return [draw_scenario(distribution, i, base_seed, stream) for i in range(count)]


def paper_scenarios(
    town: str, trials: int, base_seed: int = 0, routes: tuple[str, ...] = PAPER_ROUTES
) -> list[Scenario]:
    """The paper's suite: ``trials`` episodes (seeds ``base_seed + i``) of each route of ``town``."""
    return [
        Scenario("paper", r * trials + i, base_seed + i, town_route(town, route))
        for r, route in enumerate(routes)
        for i in range(trials)
    ]
