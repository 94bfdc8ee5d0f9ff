"""The names around the arm table that the ``caril-eval`` parser needs, light to import (no torch).

The table itself, with what each arm does, is :data:`caril_policy.evaluation.closed_loop.arms.ARMS`; its names are
listed here for the command line's help only (a test keeps the two lists equal).
"""

from caril_policy.evaluation.closed_loop.handover import RANDOM_SCORE

ARM_NAMES = (
    "caril",
    "caril_expected",
    "regression",
    "caril_calibrated",
    "classification_only",
    "caril_disagreement",
    "caril_blend",
    "caril_learned_gate",
    "caril_improved",
    "oracle_gate",
    "mc_dropout",
    "ensemble",
    "expert",
    "regression_only",
)
IMPROVED = "caril_improved"  # the rule chosen on the tune stream (evaluation.analysis.improved_choice)
EXPERT = "expert"  # the world's own controller: the ceiling, driven once for all runs
ORACLE = "oracle_gate"  # the head closer to the expert's steering: the upper bound of a gate, reported only
DEFAULT_ARMS = ("caril", "caril_expected", "regression")
# Names the results of the first caril-eval versions used for the CARIL pair; kept as aliases.
ALIASES = {"with_correction": "caril", "without_correction": "regression"}
MC_PASSES = 10
SHARED_RUN = "all_runs"  # the run name of a shared arm's trials
HANDOVER = "handover"
HANDOVER_SCORES = ("one_minus_max_p", "entropy", "disagreement", "mc_std", "ensemble_std", RANDOM_SCORE)


def handover_base(score: str) -> str:
    """The arm a hand-over on ``score`` falls back from (its policy alone: the curve's end at expert share 0)."""
    return "ensemble" if score == "ensemble_std" else "regression"


def handover_name(score: str, rate: float) -> str:
    return f"{HANDOVER}:{score}:{rate:g}"


def is_handover(arm: str) -> bool:
    return arm.startswith(HANDOVER + ":")


def driving_arms(arms) -> list[str]:
    """The arms that drive on their own (hand-over arms share the drive with the expert: own tables)."""
    return [arm for arm in arms if not is_handover(arm)]


def policy_arms(arms) -> list[str]:
    """The driving arms that are policies (the expert is the ceiling they are measured against)."""
    return [arm for arm in driving_arms(arms) if arm != EXPERT]
