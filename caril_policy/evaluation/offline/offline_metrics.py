"""Offline metrics on a held-out LeRobotDataset: the paper's Table III (per-class precision, recall, F1,
support, accuracy, macro and weighted averages), the confusion matrix and the regression error."""

import numpy as np
from sklearn.metrics import classification_report, confusion_matrix

from caril_policy.evaluation.analysis.statistics import t_interval


def offline_metrics(predictions: dict, num_bins: int, steering_scale: float) -> dict:
    """Classification report, confusion matrix and regression MAE (model and action units) from frame
    predictions (``label``, ``logits``, ``target``, ``regression``; see ``uncertainty_quality.predict_frames``)."""
    predictions = predictions | {"predicted": predictions["logits"].argmax(axis=1)}
    classes = list(range(num_bins))
    report = classification_report(
        predictions["label"], predictions["predicted"], labels=classes, output_dict=True, zero_division=0
    )
    error = np.abs(predictions["regression"] - predictions["target"])
    return {
        "accuracy": float(np.mean(predictions["label"] == predictions["predicted"])),
        "per_class": {str(c): report[str(c)] for c in classes},
        "macro_avg": report["macro avg"],
        "weighted_avg": report["weighted avg"],
        "support": len(predictions["label"]),
        "confusion_matrix": confusion_matrix(predictions["label"], predictions["predicted"], labels=classes).tolist(),
        "regression_mae_model_units": float(error.mean()),
        "regression_mae_action_units": float(error.mean() / steering_scale),
    }


SPREAD_METRICS = ("accuracy", "macro_f1", "regression_mae_model_units")


def run_spread(per_run: dict[str, dict]) -> dict:
    """Mean over training runs of accuracy, macro F1 and regression MAE, with a 95% Student-t interval
    (``None`` for a single run), and each run's value."""
    spread = {}
    for metric in SPREAD_METRICS:
        values = np.array(
            [m["macro_avg"]["f1-score"] if metric == "macro_f1" else m[metric] for m in per_run.values()], dtype=float
        )
        spread[metric] = {"mean": float(values.mean()), "ci95": t_interval(values.tolist()), "runs": values.tolist()}
    return spread
