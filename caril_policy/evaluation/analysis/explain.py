"""Why one head generalises better than the other: from the trials' per-step logs, no rerun.

Every step log holds the expert's steering at the visited state and each head's error against it (action units,
:mod:`caril_policy.evaluation.closed_loop.rollout`). Per condition:

* ``regression_head`` / ``class_head``: the mean absolute error of the regression and of the class expectation at
  the states the reference arm (``states_of``: ``caril``, else the first policy arm that logs both heads)
  visited, so both heads are judged on the same states;
* ``<arm>``: each policy arm's mean absolute action error at the states it visited itself;
* ``cases``: per case of Algorithm 1 at the reference arm's states, its share of the steps and the mean absolute
  error of the reference arm's action and of each head there;
* ``saturation``: the share of those steps whose needed steering lies at the label scale's limit,
  ``|expert_steering| * steering_scale >= 1`` (model units clip there: no label, and no bounded policy output,
  goes beyond ``1 / steering_scale`` action units; see :mod:`caril_policy.steering`), and each head's error
  on them.

Every error entry is ``{"mean_abs_error", "n_steps"}`` (``None`` without steps). In ``results.json``:
``explain.<axis>.<level>`` for every level of a driven shift axis (level 0, ``nominal``, under each axis) and
``explain.<condition>`` for every condition that is no axis level (e.g. ``held_out``, ``paper``).
"""

import numpy as np
import pandas as pd

from caril_policy.evaluation.closed_loop.conditions import Condition, driven_axes

HEADS = {"regression_head": "regression_error", "class_head": "class_error"}
REFERENCE_ARM = "caril"
CASES = (1, 2, 3, 4)


def _error(values: pd.Series) -> dict:
    values = values.dropna().abs()
    return {"mean_abs_error": float(values.mean()) if len(values) else None, "n_steps": len(values)}


def _heads(steps: pd.DataFrame) -> dict:
    return {head: _error(steps[column]) for head, column in HEADS.items()}


def reference_arm(steps: pd.DataFrame, arms: list[str]) -> str | None:
    """``caril`` when it drove, else the first of ``arms`` whose steps log both heads' errors."""
    logged = [arm for arm in arms if steps.loc[steps["arm"] == arm, list(HEADS.values())].notna().all(axis=1).any()]
    return REFERENCE_ARM if REFERENCE_ARM in logged else next(iter(logged), None)


def explain_condition(steps: pd.DataFrame, arms: list[str], steering_scale: float) -> dict:
    """One condition's explanation from its steps (every run and arm)."""
    reference = reference_arm(steps, arms)
    entry: dict = {"states_of": reference}
    own = steps[steps["arm"] == reference] if reference is not None else steps.iloc[:0]
    entry |= _heads(own)
    for arm in arms:
        if (steps["arm"] == arm).any():
            entry[arm] = _error(steps.loc[steps["arm"] == arm, "action_error"])
    total = max(len(own), 1)
    entry["cases"] = {
        str(case): {"share": float((own["case"] == case).sum() / total), "action": _error(in_case["action_error"])}
        | _heads(in_case)
        for case in CASES
        for in_case in [own[own["case"] == case]]
    }
    saturated = own[np.abs(own["expert_steering"]) * steering_scale >= 1.0]
    entry["saturation"] = {"share": float(len(saturated) / total), "limit_action_units": 1.0 / steering_scale}
    entry["saturation"] |= _heads(saturated)
    return entry


def explain(steps: pd.DataFrame, conditions: list[Condition], arms: list[str], steering_scale: float) -> dict:
    """``explain.<axis>.<level>`` and ``explain.<condition>`` (conditions outside every driven axis)."""
    by_condition = {
        c.name: explain_condition(steps[steps["condition"] == c.name], arms, steering_scale) for c in conditions
    }
    axes = driven_axes(conditions)
    result: dict = {axis: {str(k): by_condition[c.name] for k, c in levels.items()} for axis, levels in axes.items()}
    in_axes = {c.name for levels in axes.values() for c in levels.values()}
    return result | {name: entry for name, entry in by_condition.items() if name not in in_axes}
