"""Where a round's expert labels come from: the strategies compared at equal numbers of labels (``budget``).

* ``bc``: more behaviour-cloning demonstrations: the expert drives the round's roads with the same DART
  noise as caril-collect and the first ``budget`` frames are labelled.
* ``dagger``: the policy drives (CARIL with its correction) and the expert labels the visited states in
  the order visited until the budget is spent (DAgger with beta = 0).
* ``hg_dagger:<score>``: the policy drives and the expert takes over where ``score`` exceeds its threshold
  (the validation frames' quantile for the target hand-over rate, as caril-eval's hand-over arms), for at
  least ``hold`` steps; only the take-over states are labelled (HG-DAgger), the first ``budget`` of them.
* ``confidence:<score>``: the policy drives alone; the ``budget`` visited states with the highest score
  are labelled.
* ``random``: the policy drives alone; ``budget`` visited states drawn uniformly (a seeded draw): the
  control that tells whether choosing by score matters.

Every visited frame carries what its label row needs (image, expert action, executed action, pose, lane,
progress), the strategy's score (NaN without one) and whether the expert was driving.
"""

from dataclasses import dataclass

import numpy as np

from caril_policy.data.collect.dart import drive
from caril_policy.evaluation.closed_loop.handover import logged_score
from caril_policy.evaluation.closed_loop.rollout import run_trials
from caril_policy.sim import CarilDrivingEnv

SCORES = ("one_minus_max_p", "entropy", "disagreement", "mc_std")  # the scores one policy gives in closed loop
NAMES = "bc, dagger, hg_dagger:<score>, confidence:<score>, random"
RANDOM_PICK = 0x5A  # the random strategy's draw: a word of its seed sequence


@dataclass(frozen=True)
class Strategy:
    name: str
    driver: str  # "expert", "policy" or "handover"
    pick: str  # "first", "takeover", "top_score" or "random"
    score: str | None = None

    def select(self, visits: list[dict], budget: int, seed: tuple[int, ...] = (0,)) -> list[int]:
        """Indices (in visit order) of the visited frames the expert labels: at most ``budget``; ``seed``
        seeds the ``random`` draw."""
        if self.pick == "first":
            return list(range(min(budget, len(visits))))
        if self.pick == "takeover":
            return [i for i, v in enumerate(visits) if v["expert_driving"]][:budget]
        if self.pick == "random":
            rng = np.random.default_rng([*seed, RANDOM_PICK])
            return sorted(rng.choice(len(visits), size=min(budget, len(visits)), replace=False).tolist())
        scores = np.array([v["score"] for v in visits], dtype=float)
        return sorted(np.argsort(-scores, kind="stable")[:budget].tolist())


def parse_strategy(name: str) -> Strategy:
    """A strategy of :data:`NAMES` (``<score>`` one of :data:`SCORES`)."""
    fixed = {
        "bc": Strategy(name, "expert", "first"),
        "dagger": Strategy(name, "policy", "first"),
        "random": Strategy(name, "policy", "random"),
    }
    if name in fixed:
        return fixed[name]
    kind, _, score = name.partition(":")
    if kind not in ("hg_dagger", "confidence"):
        raise ValueError(f"unknown strategy {name!r}; choose from {NAMES}")
    if score not in SCORES:
        raise ValueError(f"unknown score {score!r} in {name!r}; choose from {', '.join(SCORES)}")
    if kind == "hg_dagger":
        return Strategy(name, "handover", "takeover", score)
    return Strategy(name, "policy", "top_score", score)


def expert_visits(scenarios, world, noise: dict) -> list[dict]:
    """Every frame of the expert driving ``scenarios`` with caril-collect's DART noise."""

    visits = []
    for index, scenario in enumerate(scenarios):
        env = CarilDrivingEnv(route=scenario.route, world=world)

        def on_frame(obs, info, executed, index=index):
            visits.append(_visit(index, obs["pixels"][world.camera], info, executed, np.nan, True))

        drive(env, scenario.seed, {"noise": noise, "fps": world.policy_frequency}, on_frame)
        env.close()
    return visits


def policy_visits(arm, scenarios, world, stream_seeds: list[int], score: str | None) -> list[dict]:
    """Every frame of ``arm`` driving ``scenarios`` (one batch), in scenario then step order."""

    per_trial: list[list[dict]] = [[] for _ in scenarios]

    def on_step(i, image, info, record):
        value = float(logged_score(record, score)) if score else np.nan
        per_trial[i].append(_visit(i, image, info, record["applied_action"], value, bool(record["expert_driving"] > 0)))

    run_trials(arm, scenarios, world, stream_seeds, on_step=on_step)
    return [visit for trial in per_trial for visit in trial]


def _visit(index: int, image, info: dict, executed: float, score: float, expert_driving: bool) -> dict:
    return {
        "scenario": index,
        "image": np.array(image, copy=True),
        "action": float(info["expert_action"]),
        "executed_action": float(executed),
        "pose": [*info["position"], info["heading"]],
        "lane": [info["lateral_offset"], info["heading_error"]],
        "progress": [info["progress"], info["progress_fraction"]],
        "expert_steering": float(info["expert_steering"]),
        "score": score,
        "expert_driving": expert_driving,
    }
