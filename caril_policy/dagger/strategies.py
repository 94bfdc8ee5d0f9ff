"""Where a round's expert labels come from: the strategies compared at equal numbers of labels.

* ``bc``: more behaviour-cloning demonstrations: the expert drives new roads with the same DART noise as
  caril-collect and the first ``budget`` frames are labelled.
* ``dagger``: the policy drives (CARIL with its correction, no hand-over) and the expert labels every
  visited state, in the order visited, until the budget is spent (DAgger with beta = 0).
* ``confidence:<score>``: the policy drives with hand-over to the expert when ``score`` exceeds its
  threshold for the target rate on the validation frames (HG-/ThriftyDAgger); the expert labels the
  ``budget`` visited states with the highest score (the take-overs are among them).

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
CONFIDENCE = "confidence"


@dataclass(frozen=True)
class Strategy:
    name: str
    driver: str  # "expert", "policy" or "handover"
    score: str | None = None

    def select(self, visits: list[dict], budget: int) -> list[int]:
        """Indices (in visit order) of the visited frames the expert labels: at most ``budget``."""
        if self.driver != "handover":
            return list(range(min(budget, len(visits))))
        scores = np.array([v["score"] for v in visits], dtype=float)
        return sorted(np.argsort(-scores, kind="stable")[:budget].tolist())


def parse_strategy(name: str) -> Strategy:
    """``bc``, ``dagger`` or ``confidence:<score>`` (a score of :data:`SCORES`)."""
    if name == "bc":
        return Strategy(name, "expert")
    if name == "dagger":
        return Strategy(name, "policy")
    kind, _, score = name.partition(":")
    if kind != CONFIDENCE:
        raise ValueError(f"unknown strategy {name!r}; choose from bc, dagger, confidence:<score>")
    if score not in SCORES:
        raise ValueError(f"unknown score {score!r} in {name!r}; choose from {', '.join(SCORES)}")
    return Strategy(name, "handover", score)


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
