"""Is the confidence any good? Offline calibration and error detection, closed-loop failure prediction.

* Offline, per frame of a labelled dataset (the prepared test split, shifted sets recorded by
  caril-collect): the classification head's calibration (ECE over 15 bins from torchmetrics, NLL,
  Brier, a reliability curve from scikit-learn) before and after temperature scaling, and how well
  each uncertainty score (:data:`caril_policy.uncertainty.SCORES`) flags frames whose regression error
  exceeds one bin width: AUROC and AUPRC (scikit-learn), and the risk-coverage curve with its area
  (AURC: mean absolute error of the kept frames as the least confident ones are dropped). The fair test
  of the classifier's own scores as well: how well ``one_minus_max_p`` and ``entropy`` flag the frames the
  classifier itself gets wrong (argmax != label): the maximum-softmax-probability baseline of Hendrycks &
  Gimpel (2017), ``misclassification_auroc`` beside each score's AUROC for regression errors.
* Closed loop, per step of every trial: AUROC of "the car leaves the lane within the next k steps"
  from each score, and the median lead time between the first step whose score exceeds its
  threshold (the score's 90th percentile on the validation set) and the departure.
"""

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F
from sklearn.calibration import calibration_curve
from sklearn.metrics import average_precision_score, roc_auc_score
from torchmetrics.functional.classification import multiclass_calibration_error
from tqdm import tqdm

from caril_policy.evaluation.analysis.statistics import t_interval
from caril_policy.evaluation.closed_loop.arms import LoadedPolicy
from caril_policy.steering import steering_labels, to_model_units
from caril_policy.uncertainty import SCORES, ensemble_spread, fit_temperature, mc_dropout, single_pass_scores

ECE_BINS = 15
COVERAGE_POINTS = 21  # risk-coverage curve stored at 0, 5, ..., 100% coverage
HORIZONS = (10, 20)  # steps ahead for closed-loop failure prediction
THRESHOLD_QUANTILE = 0.9
MISCLASSIFICATION_SCORES = ("one_minus_max_p", "entropy")  # the classifier's own scores (MSP baseline)


@torch.no_grad()
def predict_frames(loaded: LoadedPolicy, dataset, mc_passes: int, seed: int = 0, batch_size: int = 64) -> dict:
    """Per frame of ``dataset``: label, model-unit target, regression, logits, CARIL's scores and the
    MC-dropout std (masks from a generator seeded with ``seed``, so the result is reproducible)."""
    policy = loaded.policy
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0)
    scale, edges = policy.config.steering_scale, policy.bin_edges
    generator = torch.Generator(device=edges.device).manual_seed(seed)
    columns: dict[str, list[torch.Tensor]] = {}
    for batch in tqdm(loader, desc="offline predictions", unit="batch", leave=False):
        action = batch["action"].reshape(-1)
        images = loaded.preprocessor({policy.image_key: batch[policy.image_key]})[policy.image_key]
        policy.select_action({policy.image_key: images}, correction=False)
        step = policy.last_step
        logits = policy.model(images)[1]
        passes, _ = mc_dropout(policy.model, images, mc_passes, [generator] * len(images))
        values = {
            "label": steering_labels(action, scale, edges.cpu()),
            "target": to_model_units(action, scale),
            "regression": step.regression,
            "logits": logits,
            **single_pass_scores(step.regression, step.correction, edges),
            "mc_std": passes.std(dim=0, correction=0),
        }
        for key, value in values.items():
            columns.setdefault(key, []).append(value.cpu())
    return {key: torch.cat(values).numpy() for key, values in columns.items()}


def ensemble_frames(per_run: list[dict]) -> dict:
    """The ensemble's frames: mean regression and the std across runs (same frames, same order)."""
    mean, std = ensemble_spread(torch.as_tensor(np.stack([p["regression"] for p in per_run])))
    return {"target": per_run[0]["target"], "regression": mean.numpy(), "ensemble_std": std.numpy()}


def calibration(logits: np.ndarray, labels: np.ndarray, temperature: float = 1.0) -> dict:
    """ECE (15 bins, top label), NLL and multiclass Brier of ``softmax(logits / temperature)``, and the
    reliability curve (mean confidence and accuracy per non-empty confidence bin)."""
    scaled = torch.as_tensor(logits, dtype=torch.float64) / temperature
    target = torch.as_tensor(labels, dtype=torch.long)
    probs = scaled.softmax(dim=1)
    confidence, predicted = probs.max(dim=1)
    correct = (predicted == target).numpy()
    accuracy, mean_confidence = calibration_curve(correct, confidence.numpy(), n_bins=ECE_BINS, strategy="uniform")
    one_hot = F.one_hot(target, probs.shape[1]).to(probs.dtype)
    return {
        "ece": float(multiclass_calibration_error(probs, target, probs.shape[1], n_bins=ECE_BINS, norm="l1")),
        "nll": float(F.cross_entropy(scaled, target)),
        "brier": float(((probs - one_hot) ** 2).sum(dim=1).mean()),
        "reliability": {"confidence": mean_confidence.tolist(), "accuracy": accuracy.tolist()},
    }


def risk_coverage(score: np.ndarray, error: np.ndarray) -> tuple[list[float], float]:
    """Mean error of the kept frames at 0-100% coverage (the most confident kept first; ties keep their
    order) and the area under the full curve (AURC, mean over every coverage level)."""
    order = np.argsort(score, kind="stable")
    cumulative = np.cumsum(error[order]) / np.arange(1, len(error) + 1)
    coverage = np.linspace(0.0, 1.0, COVERAGE_POINTS)[1:]
    at = np.maximum(np.ceil(coverage * len(error)).astype(int) - 1, 0)
    return [float(cumulative[0]), *map(float, cumulative[at])], float(cumulative.mean())


def detection(scores: dict[str, np.ndarray], error: np.ndarray, bin_width: float) -> dict:
    """Per score: AUROC and AUPRC at flagging |regression error| > ``bin_width``, the risk-coverage
    curve and AURC (``None`` AUROC / AUPRC when every frame or none is an error)."""
    flagged = error > bin_width
    result = {}
    for name, score in scores.items():
        curve, aurc = risk_coverage(score, error)
        both = 0 < flagged.sum() < len(flagged)
        result[name] = {
            "auroc": float(roc_auc_score(flagged, score)) if both else None,
            "auprc": float(average_precision_score(flagged, score)) if both else None,
            "aurc": aurc,
            "risk_coverage": curve,
            "error_rate": float(flagged.mean()),
        }
    return result


def misclassification_detection(frames: dict) -> dict:
    """Per classifier score: AUROC at flagging the frames whose most probable class is not the label (``None``
    when every frame or none is misclassified), and the misclassification rate."""
    wrong = frames["logits"].argmax(axis=1) != frames["label"]
    both = 0 < wrong.sum() < len(wrong)
    return {
        score: {"auroc": float(roc_auc_score(wrong, frames[score])) if both else None, "rate": float(wrong.mean())}
        for score in MISCLASSIFICATION_SCORES
        if score in frames
    }


def _misclassification_summary(by_run: dict[str, dict]) -> dict:
    """Per classifier score, the mean over runs of its misclassification AUROC (Student-t interval) and rate."""
    per_run = {run: misclassification_detection(frames) for run, frames in by_run.items()}
    summary = {}
    for score in next(iter(per_run.values())):
        aurocs = [per_run[run][score]["auroc"] for run in per_run]
        summary[score] = {
            "misclassification_auroc": _mean(aurocs),
            "misclassification_auroc_ci95": t_interval(aurocs),
            "misclassification_rate": _mean([per_run[run][score]["rate"] for run in per_run]),
        }
    return summary


def offline_quality(per_run: dict[str, dict[str, dict]], validation: dict[str, dict] | None, bin_width: float) -> dict:
    """Calibration and error detection per split, from ``per_run[run][split]`` frame predictions and
    (optionally) each run's validation frames (temperature fit and score thresholds)."""
    splits = list(next(iter(per_run.values())))
    runs = list(per_run)
    temperatures = {
        run: fit_temperature(validation[run]["logits"], validation[run]["label"]) if validation else 1.0 for run in runs
    }
    result = {"temperature": temperatures, "calibration": {}, "uncertainty": {}}
    for split in splits:
        by_run = {run: per_run[run][split] for run in runs}
        calibrated = {}
        for run, frames in by_run.items():
            before = calibration(frames["logits"], frames["label"])
            after = calibration(frames["logits"], frames["label"], temperatures[run])
            calibrated[run] = {"before": before, "after": after}
        result["calibration"][split] = _calibration_summary(calibrated, temperatures)
        detections = {
            run: detection({k: f[k] for k in SCORES if k in f}, np.abs(f["regression"] - f["target"]), bin_width)
            for run, f in by_run.items()
        }
        summary = _detection_summary(detections)
        for score, entry in _misclassification_summary(by_run).items():
            summary[score] |= entry
        if len(runs) > 1:
            ensemble = ensemble_frames(list(by_run.values()))
            error = np.abs(ensemble["regression"] - ensemble["target"])
            summary |= detection({"ensemble_std": ensemble["ensemble_std"]}, error, bin_width)
        result["uncertainty"][split] = summary
    return result


def _mean(values: list[float | None]) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def _calibration_summary(calibrated: dict, temperatures: dict) -> dict:
    """Mean over runs of ECE / NLL / Brier before and after temperature scaling, and each run's."""
    runs = list(calibrated)
    return {
        "ece": _mean([calibrated[r]["before"]["ece"] for r in runs]),
        "ece_temperature": _mean([calibrated[r]["after"]["ece"] for r in runs]),
        "nll": _mean([calibrated[r]["before"]["nll"] for r in runs]),
        "nll_temperature": _mean([calibrated[r]["after"]["nll"] for r in runs]),
        "brier": _mean([calibrated[r]["before"]["brier"] for r in runs]),
        "brier_temperature": _mean([calibrated[r]["after"]["brier"] for r in runs]),
        "temperature": _mean([temperatures[r] for r in runs]),
        "runs": calibrated,
    }


def _detection_summary(detections: dict[str, dict]) -> dict:
    """Per score, the mean over runs of AUROC / AUPRC / AURC with a Student-t interval over runs, and the
    mean risk-coverage curve."""
    runs = list(detections)
    summary = {}
    for score in detections[runs[0]]:
        entries = [detections[r][score] for r in runs]
        keys = ("auroc", "auprc", "aurc")
        summary[score] = {key: _mean([e[key] for e in entries]) for key in (*keys, "error_rate")}
        summary[score] |= {f"{key}_ci95": t_interval([e[key] for e in entries]) for key in keys}
        summary[score] |= {
            "risk_coverage": np.mean([e["risk_coverage"] for e in entries], axis=0).tolist(),
            "runs": {r: {k: detections[r][score][k] for k in ("auroc", "auprc", "aurc")} for r in runs},
        }
    return summary


def thresholds(validation: dict[str, dict] | None) -> dict[str, dict[str, float]]:
    """Per run, each score's ``THRESHOLD_QUANTILE`` on the validation frames (ensemble: over the runs' std)."""
    if not validation:
        return {}
    table = {
        run: {name: float(np.quantile(frames[name], THRESHOLD_QUANTILE)) for name in SCORES if name in frames}
        for run, frames in validation.items()
    }
    if len(validation) > 1:
        std = ensemble_frames(list(validation.values()))["ensemble_std"]
        for run in table:
            table[run]["ensemble_std"] = float(np.quantile(std, THRESHOLD_QUANTILE))
    return table


def failure_prediction(steps: pd.DataFrame, limits: dict[str, dict[str, float]]) -> dict:
    """``condition -> arm -> score -> {auroc_k10, auroc_k20, median_lead_s, departures, flagged}``
    from the per-step scores of every trial (pooled over runs)."""
    result: dict = {}
    for (condition, arm), group in steps.groupby(["condition", "arm"], sort=False):
        by_score = {}
        for score in SCORES:
            if score not in group or group[score].isna().all():
                continue
            values = group[score].to_numpy()
            entry = {}
            for k in HORIZONS:
                soon = (group["steps_to_departure"] <= k).to_numpy()
                entry[f"auroc_k{k}"] = float(roc_auc_score(soon, values)) if 0 < soon.sum() < len(soon) else None
            entry |= _lead_times(group, score, limits)
            by_score[score] = entry
        result.setdefault(condition, {})[arm] = by_score
    return result


def _lead_times(group: pd.DataFrame, score: str, limits: dict[str, dict[str, float]]) -> dict:
    """Median seconds between the first step above the run's threshold and the departure, over the
    departed trials that crossed it before departing."""
    leads, departed, flagged = [], 0, 0
    for (run, _), trial in group.groupby(["run", "scenario"], sort=False):
        if not np.isfinite(trial["steps_to_departure"].iloc[0]):
            continue
        departed += 1
        limit = limits.get(run, {}).get(score)
        if limit is None:
            continue
        above = trial[trial[score] > limit]
        if len(above):
            flagged += 1
            leads.append(above["steps_to_departure"].iloc[0] / trial["fps"].iloc[0])
    return {"departures": departed, "flagged": flagged, "median_lead_s": float(np.median(leads)) if leads else None}
