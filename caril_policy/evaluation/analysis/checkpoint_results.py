"""Stage 5 of caril-eval, statistics: each checkpoint's results: the offline quality, the closed-loop
failure prediction, per condition every arm with intervals and the compared pairs, per shift axis its levels and
summaries, the primary comparisons (every p-value multiplicity-adjusted), the explanation of the heads'
errors against the expert (:mod:`~caril_policy.evaluation.analysis.explain`), and on the tune stream the choice
of the improved correction (:mod:`~caril_policy.evaluation.analysis.improved_choice`)."""

import pandas as pd

from caril_policy.evaluation.analysis.axes import axes_results
from caril_policy.evaluation.analysis.explain import explain
from caril_policy.evaluation.analysis.improved_choice import choose
from caril_policy.evaluation.analysis.statistics import adjust_pairs
from caril_policy.evaluation.closed_loop.arm_names import SHARED_RUN, policy_arms
from caril_policy.evaluation.closed_loop.experiment import condition_results
from caril_policy.evaluation.offline.offline_metrics import run_spread
from caril_policy.evaluation.offline.uncertainty_quality import failure_prediction, thresholds
from caril_policy.evaluation.state import Evaluation


def analyse(evaluation: Evaluation) -> None:
    protocol = evaluation.plan.protocol
    for checkpoint in evaluation.checkpoints.values():
        validation, frame, quality = checkpoint.validation, checkpoint.rows, checkpoint.quality
        first = next(iter(checkpoint.loaded))
        steps = pd.concat(checkpoint.steps, ignore_index=True)
        scale = checkpoint.loaded[first].policy.config.steering_scale
        limits = thresholds(validation) | ({SHARED_RUN: thresholds(validation)[first]} if validation else {})
        checkpoint.results = {
            "classification": checkpoint.classification,
            "classification_spread": run_spread(checkpoint.classification),
            "calibration": quality["calibration"],
            "uncertainty": quality["uncertainty"],
            "temperature": quality["temperature"],
            "failure_prediction": failure_prediction(steps, limits),
            "explain": explain(steps, list(protocol.conditions), policy_arms(protocol.arms), scale),
        }
        conditions = {
            c.name: condition_results(frame[frame["condition"] == c.name], protocol.arms, c)
            for c in protocol.conditions
        }
        axes, primary = axes_results(frame, list(protocol.conditions), conditions)
        levels = {c.name for c in protocol.conditions if c.axis is not None}
        checkpoint.results |= {
            "conditions": adjust_pairs(conditions, primary, levels),
            "axes": axes,
            "primary": primary,
        }
        if protocol.stream == "tune":
            checkpoint.results["improved_correction"] = choose(frame, steps, protocol.scenarios)
