"""A hand-over score's trade-off as one number: the area under the departure rate against the share of the
distance the expert drove, over the threshold sweep (the target rates of ``--handover-rates``).

The curve is anchored at expert share 0 by the policy alone (the arm the hand-over falls back from,
:func:`~caril_policy.evaluation.closed_loop.arm_names.handover_base`: a threshold never crossed) and at share 1
by the expert alone (a threshold always crossed), so every score's curve spans the same range and the areas
compare; between the anchors and the measured points the trapezoid rule interpolates linearly. Lower is
better; the random hand-over at the same rates is the reference.

Run-aware: the area is computed per training run (the run's mean expert share and departure rate at each
rate, sorted by share), then averaged over runs with a Student-t interval over them
(:func:`~caril_policy.evaluation.analysis.statistics.t_interval`). A shared arm (the ensemble's hand-over,
driven once for all runs) is one unit: its area has no interval.
"""

import numpy as np
import pandas as pd

from caril_policy.evaluation.analysis.statistics import t_interval
from caril_policy.evaluation.closed_loop.arm_names import EXPERT, HANDOVER, SHARED_RUN, handover_base
from caril_policy.evaluation.closed_loop.handover import RANDOM_SCORE

SUMMARY = "summary"  # the key of a score's summary beside its per-rate entries


def anchored_area(shares, departure_rates, policy_alone: float, expert_alone: float) -> float:
    """Trapezoid area under ``departure_rates`` against ``shares`` (expert shares in [0, 1]), with the points
    (0, ``policy_alone``) and (1, ``expert_alone``) added."""
    x = np.concatenate([[0.0], np.asarray(shares, dtype=float), [1.0]])
    y = np.concatenate([[policy_alone], np.asarray(departure_rates, dtype=float), [expert_alone]])
    order = np.argsort(x, kind="stable")  # a measured share of exactly 0 or 1 stays beside its anchor
    return float(np.trapezoid(y[order], x[order]))


def rate_entries(curve: dict) -> dict:
    """A score's per-rate entries (``rate -> entry``) in increasing rate, without its summary."""
    return {rate: curve[rate] for rate in sorted((k for k in curve if k != SUMMARY), key=float)}


def _per_run(trials: pd.DataFrame, arm: str, metric: str) -> dict:
    return trials.loc[trials["arm"] == arm].groupby("run")[metric].mean().to_dict()


def _at(values: dict, run: str) -> float:
    """A run's value, or the shared arm's (driven once) for every run."""
    return values[run] if run in values else values[SHARED_RUN]


def run_areas(trials: pd.DataFrame, score: str, rates: list[str]) -> dict[str, float]:
    """``run -> area`` of the hand-over on ``score`` over ``rates`` (the arms ``handover:<score>:<rate>``)."""
    arms = [f"{HANDOVER}:{score}:{rate}" for rate in rates]
    departures = [_per_run(trials, arm, "departure") for arm in arms]
    shares = [_per_run(trials, arm, "expert_share") for arm in arms]
    policy, expert = _per_run(trials, handover_base(score), "departure"), _per_run(trials, EXPERT, "departure")
    return {
        run: anchored_area([s[run] for s in shares], [d[run] for d in departures], _at(policy, run), _at(expert, run))
        for run in departures[0]
    }


def _paired(left: dict[str, float], right: dict[str, float]) -> list[float]:
    """Per-run differences of two areas; a shared arm's single area against each run of the other."""
    if list(left) == [SHARED_RUN] or list(right) == [SHARED_RUN]:
        return [_at(left, run) - _at(right, run) for run in (right if list(left) == [SHARED_RUN] else left)]
    return [left[run] - right[run] for run in left if run in right]


def handover_summaries(trials: pd.DataFrame, curves: dict, statistics: dict) -> dict[str, dict]:
    """``score -> {area, ci95, run_areas, policy_alone, expert_alone, expert_share_range, vs_random}`` of a
    condition's hand-over ``curves`` (``score -> rate -> entry``), from its ``trials`` and per-arm
    ``statistics`` (the anchors' departure rates with their Wilson intervals, for the figure)."""
    areas = {score: run_areas(trials, score, list(rate_entries(curve))) for score, curve in curves.items()}
    summaries = {}
    for score, curve in curves.items():
        anchors = {"policy_alone": handover_base(score), "expert_alone": EXPERT}
        shares = [entry["expert_share"]["mean"] for entry in rate_entries(curve).values()]
        summary = {
            "area": float(np.mean(list(areas[score].values()))),
            "ci95": t_interval(list(areas[score].values())),
            "run_areas": areas[score],
            **{
                key: {"arm": arm, **{k: statistics[arm][k] for k in ("departure_rate", "ci95")}}
                for key, arm in anchors.items()
            },
            "expert_share_range": [min(shares), max(shares)],
        }
        if score != RANDOM_SCORE and RANDOM_SCORE in areas:
            differences = _paired(areas[score], areas[RANDOM_SCORE])
            summary["vs_random"] = {"difference": float(np.mean(differences)), "ci95": t_interval(differences)}
        summaries[score] = summary
    return summaries
