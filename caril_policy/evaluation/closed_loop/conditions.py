"""Named test conditions and shift axes of the closed-loop experiment: which scenarios, and what changes.

A condition draws its scenarios from a suite (a scenario distribution of :mod:`caril_policy.sim.scenarios`,
or the paper's three routes), possibly with some of the distribution's ranges changed
(``distribution_changes``), and applies ``world_overrides`` (fields of :class:`~caril_policy.sim.world.World`)
to the world the policy was trained in. Every arm drives the same scenarios with the same spawn and
disturbance.

A shift axis (:data:`AXES`) changes ONE factor of the training distribution, in severity levels: level 0 is
the training distribution itself (the ``nominal`` condition, shared by every axis), level k the condition
``<axis>:<k>``. The levels of a scenario-distribution axis draw the same roads as level 0 with only that
factor moved (see :func:`~caril_policy.sim.scenarios.draw_scenario`), so scenario i of every level is the
same road, spawn and disturbance sequence. The old named conditions stay, as levels: ``disturbed`` is
``disturbance:4`` and ``dusk`` is ``lighting:3`` (that level is the named condition, under its name).

Axes (level 0: the training distribution; levels 1 .. 4):

* ``curvature``: turn radii scaled (train 20-50 m), smallest radius 17, 15, 13.5, 12 m;
* ``lane_width``: lanes wider (train 3.0-3.5 m) by 0.25, 0.5, 0.75, 1.0 m;
* ``disturbance``: OU steering disturbance sigma 0.03, 0.06, 0.09, 0.12 (from 0.14 the expert departs);
* ``lighting``: the palette moved 0.25, 0.5, 1.0 (dusk) and 1.5 of the way from day to dusk;
* ``blur``, ``noise``, ``occlusion``: camera degradations of :mod:`caril_policy.sim.corruption`, severity 1-4.
"""

import dataclasses
from dataclasses import dataclass, field

from caril_policy.sim.corruption import SEVERITIES
from caril_policy.sim.scenarios import DISTRIBUTIONS, Scenario, draw_scenarios, paper_scenarios
from caril_policy.sim.world import World

DISTURBANCE = {"disturbance_sigma": 0.12}  # theta: the world's own
NOMINAL = "nominal"


@dataclass(frozen=True)
class Condition:
    name: str
    description: str
    suite: str  # a scenario distribution, or "paper"
    world_overrides: dict = field(default_factory=dict)
    distribution_changes: dict = field(default_factory=dict)  # ranges of the suite's distribution replaced
    axis: str | None = None  # the shift axis this condition is a level of (None for level 0: every axis')
    level: int | None = None

    def world(self, trained: World) -> World:
        return trained.replace(**self.world_overrides)

    def scenarios(
        self, count: int, seed: int, paper_town: str, paper_trials: int, stream: str = "eval"
    ) -> list[Scenario]:
        """``count`` scenarios of the suite from ``stream`` (for ``paper``: ``paper_trials`` per route of
        ``paper_town``; its routes are fixed, so it has the evaluation stream only)."""
        if self.suite == "paper":
            if stream != "eval":
                raise ValueError(
                    f"the {self.name} condition drives the paper's fixed routes: it has no {stream} stream"
                )
            return paper_scenarios(paper_town, paper_trials, seed)
        distribution = dataclasses.replace(DISTRIBUTIONS[self.suite], **self.distribution_changes)
        return draw_scenarios(distribution, count, seed, stream=stream)


@dataclass(frozen=True)
class Axis:
    """A shift axis: ``levels[k - 1]`` is level k as (label, world overrides, distribution changes)."""

    name: str
    factor: str
    levels: tuple[tuple[str, dict, dict], ...]

    def condition(self, level: int) -> Condition:
        """Level ``level`` (0: ``nominal``; a level that is a named condition: that condition)."""
        if level == 0:
            return CONDITIONS[NOMINAL]
        return NAMED_LEVELS.get((self.name, level)) or self.level_condition(level)

    def level_condition(self, level: int) -> Condition:
        label, world, distribution = self.levels[level - 1]
        return Condition(
            f"{self.name}:{level}", f"{self.factor}: {label}", "train", world, distribution, self.name, level
        )


def _scaled(values: tuple[float, float], factor: float) -> tuple[float, float]:
    return (round(values[0] * factor, 3), round(values[1] * factor, 3))


def _shifted(values: tuple[float, float], by: float) -> tuple[float, float]:
    return (round(values[0] + by, 3), round(values[1] + by, 3))


_TRAIN = DISTRIBUTIONS["train"]


def _range_axis(name: str, factor: str, field: str, label: str, change, amounts: tuple[float, ...]) -> Axis:
    """An axis that moves one range of the training distribution: level k's is ``change(range, amounts[k - 1])``."""
    levels = []
    for amount in amounts:
        low, high = change(getattr(_TRAIN, field), amount)
        levels.append((f"{label} {low:g}-{high:g} m", {}, {field: (low, high)}))
    return Axis(name, factor, tuple(levels))


AXES: dict[str, Axis] = {
    axis.name: axis
    for axis in (
        _range_axis("curvature", "turn radii scaled", "radius", "radius", _scaled, (0.85, 0.75, 0.675, 0.6)),
        _range_axis("lane_width", "lanes wider", "lane_width", "lane width", _shifted, (0.25, 0.5, 0.75, 1.0)),
        Axis(
            "disturbance",
            "OU steering disturbance added to the applied action",
            tuple((f"sigma {s:g}", {"disturbance_sigma": s}, {}) for s in (0.03, 0.06, 0.09, 0.12)),
        ),
        Axis(
            "lighting",
            "palette moved from day towards dusk",
            tuple(
                (f"{p} of the way to dusk", {"palette": "dusk" if p == 1.0 else f"dusk:{p:g}"}, {})
                for p in (0.25, 0.5, 1.0, 1.5)
            ),
        ),
        *(
            Axis(kind, f"camera {kind}", tuple((f"severity {k}", {"corruption": f"{kind}:{k}"}, {}) for k in levels))
            for kind, levels in (("blur", range(1, SEVERITIES + 1)), ("noise", range(1, SEVERITIES + 1)))
        ),
        Axis(
            "occlusion",
            "black patches on the lens",
            tuple((f"severity {k}", {"corruption": f"occlusion:{k}"}, {}) for k in range(1, SEVERITIES + 1)),
        ),
    )
}


def _named(name: str, description: str, axis: str, level: int) -> Condition:
    """A named condition that is also a level of an axis (driven once, under this name)."""
    return dataclasses.replace(AXES[axis].level_condition(level), name=name, description=description)


CONDITIONS: dict[str, Condition] = {
    condition.name: condition
    for condition in (
        Condition(NOMINAL, "random roads of the training distribution, as recorded (level 0 of every axis)", "train"),
        _named(
            "disturbed",
            "training-distribution roads with an OU steering disturbance added to the applied action "
            "(sigma 0.12), the same sequence per scenario for every arm",
            "disturbance",
            4,
        ),
        Condition("held_out", "held-out roads: tighter curves, wider lanes, never recorded", "held_out"),
        _named("dusk", "training-distribution roads in the dusk palette (darker, dimmer markings)", "lighting", 3),
        Condition("paper", "the paper's three routes of the test town, as in its Tables IV-VI", "paper"),
        Condition("paper_disturbed", "the paper's three routes with the OU steering disturbance", "paper", DISTURBANCE),
    )
}
NAMED_LEVELS = {(c.axis, c.level): c for c in CONDITIONS.values() if c.axis is not None}
DEFAULT_CONDITIONS = ("nominal", "disturbed", "held_out", "dusk", "paper")


def axis_levels(axis: Axis) -> list[Condition]:
    """Level 0 (``nominal``) to the last level of ``axis``."""
    return [axis.condition(level) for level in range(len(axis.levels) + 1)]


def _resolve(name: str) -> list[Condition]:
    if name in CONDITIONS:
        return [CONDITIONS[name]]
    if name in AXES:
        return axis_levels(AXES[name])
    axis, _, level = name.partition(":")
    if axis in AXES and level.isdigit() and int(level) <= len(AXES[axis].levels):
        return [AXES[axis].condition(int(level))]
    raise ValueError(
        f"unknown condition {name!r}; choose from {list(CONDITIONS)}, an axis ({', '.join(AXES)}: every level) "
        "or <axis>:<level>"
    )


def check_conditions(names: list[str]) -> list[Condition]:
    """The conditions of ``names`` (condition names, axis names for all their levels, ``<axis>:<level>``), in
    order, each once (a level that is a named condition is that condition, under its name)."""
    if len(set(names)) != len(names):
        raise ValueError(f"a condition is named twice in {names}")
    chosen = {condition.name: condition for name in names for condition in _resolve(name)}
    return list(chosen.values())


def driven_axes(conditions: list[Condition]) -> dict[str, dict[int, Condition]]:
    """``axis -> level -> condition`` of every axis with a level >= 1 among ``conditions`` (level 0 is
    ``nominal`` when it is among them)."""
    axes: dict[str, dict[int, Condition]] = {}
    nominal = next((c for c in conditions if c.name == NOMINAL), None)
    for condition in conditions:
        if condition.axis is not None:
            levels = axes.setdefault(condition.axis, {0: nominal} if nominal else {})
            levels[condition.level] = condition
    return {
        axis: dict(sorted(levels.items()))
        for axis, levels in sorted(axes.items(), key=lambda a: list(AXES).index(a[0]))
    }
