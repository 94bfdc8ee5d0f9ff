"""The improved correction: the one rule beyond Algorithm 1 that the evaluation names as its candidate for
beating both heads, chosen on the ``tune`` scenario stream before the evaluation stream is driven.

* :func:`choose`: a caril-eval run on the tune stream (``--scenario-stream tune``) whose arms include
  :data:`CANDIDATES` records, per candidate, its departure rate over every tune trial (every condition, run
  and scenario) and its mean |action - expert steering| over every step; the chosen rule has the least
  departure rate, ties going to the smaller action error, then to the order of :data:`CANDIDATES`.
* :func:`read_choice`: an evaluation run given that results.json (``--improved-correction``) drives the chosen
  rule as the arm ``caril_improved`` (:data:`~caril_policy.evaluation.closed_loop.arm_names.IMPROVED`), which
  the primary comparisons name (:data:`~caril_policy.evaluation.analysis.statistics.PRIMARY_PAIRS`). It refuses
  a file that is no tune-stream choice or was made with other checkpoints.
"""

import json
from pathlib import Path

import pandas as pd

CANDIDATES = ("caril_disagreement", "caril_blend", "caril_learned_gate")
RULE = (
    "the least departure rate over every tune trial (conditions, runs and scenarios pooled); ties: the smaller "
    "mean |action - expert steering| over the steps, then the order " + ", ".join(CANDIDATES)
)


def choose(rows: pd.DataFrame, steps: pd.DataFrame, scenarios: int) -> dict | None:
    """The choice among the candidates that drove (``rows``: one per trial, ``steps``: the step scores), or
    ``None`` without any candidate."""
    ran = [arm for arm in CANDIDATES if (rows["arm"] == arm).any()]
    if not ran:
        return None
    table = {
        arm: {
            "departure_rate": float(rows.loc[rows["arm"] == arm, "departure"].mean()),
            "n_trials": int((rows["arm"] == arm).sum()),
            "mean_abs_action_error": float(steps.loc[steps["arm"] == arm, "action_error"].abs().mean()),
        }
        for arm in ran
    }
    chosen = min(ran, key=lambda arm: (table[arm]["departure_rate"], table[arm]["mean_abs_action_error"]))
    return {
        "chosen": chosen,
        "rule": RULE,
        "candidates": table,
        "conditions": sorted(rows["condition"].unique()),
        "scenarios_per_condition": scenarios,
        "n_training_runs": int(rows["run"].nunique()),
    }


def read_choice(path: Path, runs: dict[str, dict[str, str]]) -> dict:
    """The choice recorded in a tune-stream caril-eval's results.json at ``path``, made with the checkpoints
    ``runs`` (run -> label -> path); ``ValueError`` naming what is wrong otherwise."""
    try:
        results = json.loads(Path(path).read_text())
    except (OSError, ValueError) as error:
        raise ValueError(f"--improved-correction {path}: not a readable caril-eval results.json ({error})") from None
    setup = results.get("setup", {})
    if setup.get("scenario_stream") != "tune":
        raise ValueError(
            f"--improved-correction {path}: that run drove the {setup.get('scenario_stream')!r} stream; the choice "
            "must come from a caril-eval --scenario-stream tune run (never from evaluation scenarios)"
        )
    choice = results.get("improved_correction")
    if not choice:
        raise ValueError(
            f"--improved-correction {path}: that tune run drove none of the candidates {', '.join(CANDIDATES)}; "
            "rerun it with them in --arms"
        )
    if setup.get("runs") != runs:
        raise ValueError(
            f"--improved-correction {path}: the choice was made with the checkpoints {setup.get('runs')}, this run "
            f"evaluates {runs}: tune with the same --train-dir / --checkpoint and --checkpoints"
        )
    return choice | {"tune_results": str(path)}
