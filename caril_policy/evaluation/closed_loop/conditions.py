"""Named test conditions of the closed-loop experiment: which scenarios, and what changes in the world.

A well-trained model makes the correction a no-op in nominal conditions, so the experiment runs
several (see shared notes "what to expect"). Each condition draws its scenarios from a suite (a
scenario distribution of :mod:`caril_policy.sim.scenarios`, or the paper's three routes) and applies
``world_overrides`` (fields of :class:`~caril_policy.sim.world.World`) to the world the policy was
trained in. Every arm drives the same scenarios with the same spawn and disturbance.
"""

from dataclasses import dataclass, field

from caril_policy.sim.scenarios import Scenario, draw_scenarios, paper_scenarios
from caril_policy.sim.world import World

DISTURBANCE = {"disturbance_sigma": 0.12}  # theta: the world's own


@dataclass(frozen=True)
class Condition:
    name: str
    description: str
    suite: str  # a scenario distribution, or "paper"
    world_overrides: dict = field(default_factory=dict)

    def world(self, trained: World) -> World:
        return trained.replace(**self.world_overrides)

    def scenarios(self, count: int, seed: int, paper_town: str, paper_trials: int) -> list[Scenario]:
        """``count`` scenarios of the suite (for ``paper``: ``paper_trials`` per route of ``paper_town``)."""
        if self.suite == "paper":
            return paper_scenarios(paper_town, paper_trials, seed)
        return draw_scenarios(self.suite, count, seed, stream="eval")


CONDITIONS: dict[str, Condition] = {
    condition.name: condition
    for condition in (
        Condition("nominal", "random roads of the training distribution, as recorded", "train"),
        Condition(
            "disturbed",
            "training-distribution roads with an OU steering disturbance added to the applied action "
            "(sigma 0.12), the same sequence per scenario for every arm",
            "train",
            DISTURBANCE,
        ),
        Condition("held_out", "held-out roads: tighter curves, wider lanes, never recorded", "held_out"),
        Condition(
            "dusk",
            "training-distribution roads in the dusk palette (darker, dimmer markings)",
            "train",
            {"palette": "dusk"},
        ),
        Condition("paper", "the paper's three routes of the test town, as in its Tables IV-VI", "paper"),
        Condition("paper_disturbed", "the paper's three routes with the OU steering disturbance", "paper", DISTURBANCE),
    )
}
DEFAULT_CONDITIONS = ("nominal", "disturbed", "held_out", "dusk", "paper")


def check_conditions(names: list[str]) -> list[Condition]:
    unknown = [name for name in names if name not in CONDITIONS]
    if unknown:
        raise ValueError(f"unknown condition(s) {unknown}; choose from {list(CONDITIONS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"a condition is named twice in {names}")
    return [CONDITIONS[name] for name in names]
