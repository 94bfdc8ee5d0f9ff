"""Stage 6 of caril-eval, results.json: every trial in ``trials.csv``; the setup, the final checkpoint's
headline numbers and every checkpoint's results in ``results.json`` (what the report and README read)."""

import json

import pandas as pd

from caril_policy.evaluation.closed_loop.arms import arm_spec
from caril_policy.evaluation.closed_loop.conditions import driven_axes
from caril_policy.evaluation.state import Evaluation
from caril_policy.json_values import to_jsonable
from caril_policy.sim.scenarios import DISTRIBUTIONS


def write_results(evaluation: Evaluation) -> None:
    plan, output = evaluation.plan, evaluation.output
    protocol, labels = plan.protocol, plan.labels
    evaluated = evaluation.checkpoints
    pd.concat([e.rows for e in evaluated.values()], ignore_index=True).to_csv(output / "trials.csv", index=False)
    checkpoints = {label: e.results for label, e in evaluated.items()}
    final = checkpoints[labels[-1]]
    # The paper's Tables IV-VI (top-level routes / overall / paired) are of its routes: only when they ran.
    headline = next((c.name for c in protocol.conditions if c.suite == "paper"), None)
    first_run = next(iter(plan.runs))
    handover_condition = next(
        (c.name for c in protocol.conditions if any(protocol.runs_in(a, c) for a in protocol.arm_conditions)), None
    )
    results = {
        "setup": {
            "runs": plan.runs,
            "n_training_runs": len(plan.runs),
            "regression_only_runs": plan.baselines,
            "checkpoints": labels,
            "final_checkpoint": labels[-1],
            "test_dataset": str(plan.test_root),
            "val_dataset": None if plan.val_root is None else str(plan.val_root),
            "offline_sets": {name: str(root) for name, root in plan.offline_sets.items()},
            "mc_passes": plan.mc_passes,
            "world": protocol.world.to_dict(),
            "scenarios_per_condition": protocol.scenarios,
            "paper_suite": {"town": protocol.paper_town, "trials_per_route": protocol.paper_trials},
            "seed": protocol.seed,
            "scenario_stream": protocol.stream,
            "conditions": {c.name: c.description for c in protocol.conditions},
            "axes": {
                axis: [c.name for c in levels.values()] for axis, levels in driven_axes(protocol.conditions).items()
            },
            "headline_condition": headline,
            "handover_condition": handover_condition,
            "handover_hold_steps": plan.handover_hold,
            "n_points": protocol.n_points,
            "distributions": {name: vars(d) for name, d in DISTRIBUTIONS.items()},
        },
        "arms": {name: arm_spec(name).description for name in protocol.arms},
        "n_training_runs": len(plan.runs),
        "classification": final["classification"][first_run],
        **{k: final[k] for k in ("classification_spread", "calibration", "uncertainty", "failure_prediction")},
        **({k: final["conditions"][headline][k] for k in ("routes", "overall", "paired")} if headline else {}),
        "handover": final["conditions"][handover_condition]["handover"] if handover_condition else {},
        "conditions": final["conditions"],
        "axes": final["axes"],
        "primary": final["primary"],
        "explain": final["explain"],
        # the tune stream's choice of the improved correction: made by this run, or (evaluation) the one it drove
        "improved_correction": plan.improved or final.get("improved_correction"),
        "checkpoints": checkpoints,
    }
    (output / "results.json").write_text(json.dumps(to_jsonable(results), indent=2, allow_nan=False) + "\n")
    evaluation.results = results
