"""What ``caril-calibrate`` runs once its arguments are parsed (:mod:`caril_policy.evaluation.offline.calibrate`):
the temperature of a checkpoint's classification head fitted on labelled frames, and storing it."""

import json
import os
import tempfile
from pathlib import Path

from lerobot.datasets import LeRobotDataset

from caril_policy.evaluation.closed_loop.arms import load_policy
from caril_policy.evaluation.offline.uncertainty_quality import calibration, predict_frames
from caril_policy.uncertainty import fit_temperature


def fit_checkpoint_temperature(checkpoint: Path, dataset: Path, device: str) -> dict:
    """The fitted temperature, the number of frames and the calibration before and after."""
    loaded = load_policy(checkpoint, device)
    frames = predict_frames(loaded, LeRobotDataset(f"local/{dataset.name}", root=dataset), mc_passes=2)
    temperature = fit_temperature(frames["logits"], frames["label"])
    before, after = (
        calibration(frames["logits"], frames["label"]),
        calibration(frames["logits"], frames["label"], temperature),
    )
    return {"temperature": temperature, "frames": len(frames["label"]), "before": before, "after": after}


def write_temperature(checkpoint: Path, temperature: float) -> Path:
    """Set ``correction_temperature`` in ``checkpoint/config.json`` atomically."""
    path = checkpoint / "config.json"
    config = json.loads(path.read_text())
    config["correction_temperature"] = temperature
    fd, tmp = tempfile.mkstemp(dir=checkpoint, prefix=".config.", suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(config, f, indent=4)
    os.replace(tmp, path)
    return path
