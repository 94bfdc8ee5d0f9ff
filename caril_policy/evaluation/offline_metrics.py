"""Offline metrics on a held-out LeRobotDataset: the paper's Table III (per-class precision, recall, F1,
support, accuracy, macro and weighted averages), the confusion matrix and the regression error."""

import numpy as np
import torch
from lerobot.datasets import LeRobotDataset
from scipy import stats
from sklearn.metrics import classification_report, confusion_matrix
from tqdm import tqdm

from caril_policy.modeling_caril import CarilPolicy
from caril_policy.steering import steering_labels, to_model_units


@torch.no_grad()
def predict_dataset(policy: CarilPolicy, preprocessor, dataset: LeRobotDataset, batch_size: int = 64) -> dict:
    """Class labels and predictions, model-unit targets and regressions for every frame of ``dataset``."""
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0)
    scale, edges = policy.config.steering_scale, policy.bin_edges
    columns: dict[str, list[torch.Tensor]] = {"label": [], "predicted": [], "target": [], "regression": []}
    for batch in tqdm(loader, desc="offline metrics", unit="batch", leave=False):
        action = batch["action"].reshape(-1)
        policy.select_action(preprocessor({policy.image_key: batch[policy.image_key]}))
        step = policy.last_step
        columns["label"].append(steering_labels(action, scale, edges.cpu()))
        columns["predicted"].append(step.correction.class_bin.cpu())
        columns["target"].append(to_model_units(action, scale))
        columns["regression"].append(step.regression.cpu())
    return {key: torch.cat(values).numpy() for key, values in columns.items()}


def offline_metrics(predictions: dict, num_bins: int, steering_scale: float) -> dict:
    """Classification report, confusion matrix and regression MAE (model and action units)."""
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
        interval = None
        if len(values) > 1 and values.std() > 0:
            low, high = stats.t.interval(0.95, len(values) - 1, loc=values.mean(), scale=stats.sem(values))
            interval = [float(low), float(high)]
        elif len(values) > 1:
            interval = [float(values.mean())] * 2
        spread[metric] = {"mean": float(values.mean()), "ci95": interval, "runs": values.tolist()}
    return spread
