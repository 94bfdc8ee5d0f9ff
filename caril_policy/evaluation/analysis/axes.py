"""The shift axes' results: per axis and level every arm's departure rate, whether the expert could drive
the level, and per arm the mean departure rate over the shifted levels (the analogue of ImageNet-C's mean
corruption error) with its run-aware interval; and the primary comparisons on each axis' summary.

A level the ``expert`` arm departs on is flagged ``drivable: false`` and left out of every summary (it is
not a policy failure); without an expert arm, ``drivable`` is ``None`` (unchecked) and the level is kept.
"""

import pandas as pd

from caril_policy.evaluation.analysis.statistics import PRIMARY_PAIRS, hierarchical_bootstrap, run_aware_p
from caril_policy.evaluation.closed_loop.arm_names import EXPERT
from caril_policy.evaluation.closed_loop.conditions import AXES, Condition, driven_axes
from caril_policy.evaluation.closed_loop.experiment import run_differences

RATE_KEYS = ("departure_rate", "ci95", "departures", "n_trials")


def _level(condition: Condition, results: dict) -> dict:
    arms = results["arms"]
    expert = arms.get(EXPERT)
    return {
        "condition": condition.name,
        "description": condition.description,
        "drivable": None if expert is None else expert["departures"] == 0,
        "arms": {arm: {key: stats[key] for key in RATE_KEYS} for arm, stats in arms.items()},
    }


def _over_levels(frame: pd.DataFrame, names: list[str], arm: str) -> pd.DataFrame:
    """Per (run, scenario) the arm's departure rate over the conditions ``names`` (scenario i of every level
    is the same road)."""
    rows = frame[frame["condition"].isin(names) & (frame["arm"] == arm)]
    return rows.groupby(["run", "scenario"], as_index=False)["departure"].mean()


def _summary(frame: pd.DataFrame, names: list[str], arm: str) -> dict:
    stat = hierarchical_bootstrap(_over_levels(frame, names, arm), "departure")
    return {"mean_departure_rate": stat["mean"], "ci95": stat["ci95"]}


def _primary(frame: pd.DataFrame, names: list[str], a: str, b: str) -> dict:
    """a - b in the mean departure rate over the levels: interval over runs then scenarios, run-aware p."""
    left, right = (_over_levels(frame, names, arm).set_index(["run", "scenario"]) for arm in (a, b))
    difference = (left - right.reindex(left.index)).reset_index()
    stat = hierarchical_bootstrap(difference, "departure")
    per_level = frame[frame["condition"].isin(names)]
    differences = run_differences(per_level, a, b)
    return {
        "difference": stat["mean"],
        "ci95": stat["ci95"],
        "p_value": run_aware_p(list(differences.values()), int(difference["scenario"].nunique())),
        "run_differences": differences,
        "n_training_runs": len(differences),
        "levels": names,
        "tested": bool((difference["departure"] != 0).any()),
    }


def axes_results(frame: pd.DataFrame, conditions: list[Condition], by_condition: dict) -> tuple[dict, dict]:
    """``(axes, primary)``: ``axes.<axis>.{factor, levels.<level>, summary.<arm>}`` and
    ``primary.<a>__vs__<b>.<axis>`` (p-values not yet adjusted) for every axis with a shifted level."""
    axes, primary = {}, {}
    for name, levels in driven_axes(conditions).items():
        entries = {str(level): _level(c, by_condition[c.name]) for level, c in levels.items()}
        shifted = [entries[str(level)] for level in levels if level > 0]
        kept = [entry["condition"] for entry in shifted if entry["drivable"] is not False]
        arms = list(dict.fromkeys(frame.loc[frame["condition"].isin(kept), "arm"]))
        axes[name] = {
            "factor": AXES[name].factor,
            "levels": entries,
            "summary_levels": kept,
            "summary": {arm: _summary(frame, kept, arm) for arm in arms} if kept else {},
        }
        for a, b in PRIMARY_PAIRS:
            if kept and a in arms and b in arms:
                primary.setdefault(f"{a}__vs__{b}", {})[name] = _primary(frame, kept, a, b)
    return axes, primary
