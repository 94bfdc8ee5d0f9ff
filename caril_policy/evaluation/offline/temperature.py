"""What ``caril-calibrate`` runs once its arguments are parsed (:mod:`caril_policy.evaluation.offline.calibrate`):
the temperature of a checkpoint's classification head fitted on labelled frames, and storing it."""

import json
import os
import tempfile
from pathlib import Path

import torch
from lerobot.datasets import LeRobotDataset

from caril_policy.cli_support import UsageError
from caril_policy.correction import ALGORITHM1, CORRECTION_RULES
from caril_policy.correction_fit import fit_disagreement_threshold, fit_gate
from caril_policy.data.lerobot_io import dataset_problem, read_columns
from caril_policy.evaluation.closed_loop.arms import load_policy
from caril_policy.evaluation.offline.uncertainty_quality import calibration, predict_frames
from caril_policy.steering import bin_edges, steering_labels
from caril_policy.uncertainty import TEMPERATURE_BOUNDS, fit_temperature

MIN_FRAMES = 50  # validation frames below which a fitted temperature means little


def check_inputs(checkpoint: Path, dataset: Path, rule: str | None = None) -> None:
    """Refuse, before any work, an unknown correction ``rule``, a checkpoint or dataset that is not there and a
    validation set that cannot fit a temperature: fewer than ``MIN_FRAMES`` frames, or labels of a single class
    (their steering, read from the dataset's action column, binned with the checkpoint's steering scale)."""
    fitted_rules = [name for name in CORRECTION_RULES if name != ALGORITHM1]
    if rule is not None and rule not in fitted_rules:
        raise UsageError(f"--rule {rule}: choose one of {', '.join(fitted_rules)}")
    config_path = checkpoint / "config.json"
    if not config_path.is_file():
        raise UsageError(f"--checkpoint {checkpoint}: no config.json there (give a pretrained_model directory)")
    if not (dataset / "meta" / "info.json").is_file():
        raise UsageError(f"--dataset {dataset}: no LeRobot dataset there")
    problem = dataset_problem(dataset)
    if problem is not None:
        raise UsageError(f"--dataset: {problem}")
    config = json.loads(config_path.read_text())
    action = torch.as_tensor(read_columns(dataset, ["action"])["action"], dtype=torch.float32).reshape(-1)
    labels = steering_labels(action, config["steering_scale"], bin_edges(config["num_bins"]))
    if len(labels) < MIN_FRAMES:
        raise UsageError(
            f"--dataset {dataset} has {len(labels)} frame(s); temperature scaling needs at least {MIN_FRAMES} "
            "validation frames to fit one (a few frames give any temperature): pass a larger validation split"
        )
    if len(labels.unique()) < 2:
        raise UsageError(
            f"--dataset {dataset}: all {len(labels)} frames are of one steering class ({int(labels[0])}); a "
            "temperature fitted on them only sharpens the confidence: pass a validation split with varied steering"
        )


def fit_problem(temperature: float) -> str | None:
    """Why a fitted temperature must not be written: it sits at a bound of the search (the frames do not pin it)."""
    low, high = TEMPERATURE_BOUNDS
    if not low * 1.01 < temperature < high / 1.01:
        return (
            f"the fitted temperature {temperature:.4f} is the search's bound ({low:g}..{high:g}): the validation "
            "frames do not determine it (the head is right, or wrong, on nearly all of them); nothing written: "
            "calibrate on a larger, varied validation split"
        )
    return None


def fit_checkpoint_temperature(checkpoint: Path, dataset: Path, device: str, rule: str | None = None) -> dict:
    """The fitted temperature, the number of frames and the calibration before and after; with ``rule``, that
    correction rule's config values fitted on the same frames at the fitted temperature (``"rule"``)."""
    loaded = load_policy(checkpoint, device)
    frames = predict_frames(loaded, LeRobotDataset(f"local/{dataset.name}", root=dataset), mc_passes=2)
    temperature = fit_temperature(frames["logits"], frames["label"])
    before, after = (
        calibration(frames["logits"], frames["label"]),
        calibration(frames["logits"], frames["label"], temperature),
    )
    fitted = {"temperature": temperature, "frames": len(frames["label"]), "before": before, "after": after}
    if rule is not None:
        fitted["rule"] = rule_values(rule, frames, loaded.policy.bin_edges, temperature)
    return fitted


def rule_values(rule: str, frames: dict, edges: torch.Tensor, temperature: float) -> dict:
    """The config values that make ``rule`` (with its parameter fitted on ``frames``) a policy's correction."""
    values = {"correction_rule": rule}
    if rule == "disagreement":
        values["correction_disagreement_threshold"] = fit_disagreement_threshold(frames, edges, temperature)
    elif rule == "learned_gate":
        values["correction_gate"] = list(fit_gate(frames, edges, temperature))
    return values


def write_temperature(checkpoint: Path, temperature: float, rule: dict | None = None) -> Path:
    """Set ``correction_temperature`` (and a correction rule's ``rule_values``) in ``checkpoint/config.json``
    atomically."""
    path = checkpoint / "config.json"
    config = json.loads(path.read_text())
    config["correction_temperature"] = temperature
    config |= rule or {}
    fd, tmp = tempfile.mkstemp(dir=checkpoint, prefix=".config.", suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(config, f, indent=4)
    os.replace(tmp, path)
    return path
