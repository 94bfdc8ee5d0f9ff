"""Stage 5 of caril-eval, statistics: each checkpoint's results: the offline quality, the closed-loop
failure prediction, per condition every arm with intervals and the compared pairs, per shift axis its levels and
summaries, and the primary comparisons (every p-value multiplicity-adjusted)."""

import pandas as pd

from caril_policy.evaluation.analysis.axes import axes_results
from caril_policy.evaluation.analysis.statistics import adjust_pairs
from caril_policy.evaluation.closed_loop.arm_names import SHARED_RUN
from caril_policy.evaluation.closed_loop.experiment import condition_results
from caril_policy.evaluation.offline.offline_metrics import run_spread
from caril_policy.evaluation.offline.uncertainty_quality import failure_prediction, thresholds
from caril_policy.evaluation.state import Evaluation


def analyse(evaluation: Evaluation) -> None:
    protocol = evaluation.plan.protocol
    for checkpoint in evaluation.checkpoints.values():
        validation, frame, quality = checkpoint.validation, checkpoint.rows, checkpoint.quality
        first = next(iter(checkpoint.loaded))
        limits = thresholds(validation) | ({SHARED_RUN: thresholds(validation)[first]} if validation else {})
        checkpoint.results = {
            "classification": checkpoint.classification,
            "classification_spread": run_spread(checkpoint.classification),
            "calibration": quality["calibration"],
            "uncertainty": quality["uncertainty"],
            "temperature": quality["temperature"],
            "failure_prediction": failure_prediction(pd.concat(checkpoint.steps, ignore_index=True), limits),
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
