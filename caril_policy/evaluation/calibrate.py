"""``caril-calibrate``: temperature scaling of a checkpoint's classification head on a validation set.

    caril-calibrate --checkpoint outputs/train/checkpoints/last/pretrained_model --dataset data/val --write

fits the temperature T that minimises the NLL of ``softmax(logits / T)`` on the labelled frames of
``--dataset`` (never the test split), prints ECE / NLL / Brier before and after, and with ``--write``
stores T as ``correction_temperature`` in the checkpoint's ``config.json``, which the correction then uses.
A validation set of fewer than 50 frames or of one steering class is refused before any work, and a T at the
search's bound (the frames do not determine it) is never written (exit code 1).
"""

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from caril_policy.cli_support import UsageError, parse_and_validate

MIN_FRAMES = 50  # validation frames below which a fitted temperature means little


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="caril-calibrate", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--checkpoint", type=Path, required=True, help="a pretrained_model directory")
    parser.add_argument("--dataset", type=Path, required=True, help="a labelled LeRobotDataset (validation frames)")
    parser.add_argument(
        "--write", action="store_true", help="store the fitted temperature in the checkpoint's config.json"
    )
    parser.add_argument("--device", default="cpu", help="torch device")
    return parser


def validate(args) -> None:
    """Refuse, before any work, a checkpoint or dataset that is not there and a validation set that cannot fit a
    temperature: fewer than ``MIN_FRAMES`` frames, or labels of a single class (their steering, read from the
    dataset's action column, binned with the checkpoint's steering scale)."""
    import torch

    from caril_policy.data.lerobot_io import dataset_problem, read_columns
    from caril_policy.steering import bin_edges, steering_labels

    config_path = args.checkpoint / "config.json"
    if not config_path.is_file():
        raise UsageError(f"--checkpoint {args.checkpoint}: no config.json there (give a pretrained_model directory)")
    if not (args.dataset / "meta" / "info.json").is_file():
        raise UsageError(f"--dataset {args.dataset}: no LeRobot dataset there")
    problem = dataset_problem(args.dataset)
    if problem is not None:
        raise UsageError(f"--dataset: {problem}")
    config = json.loads(config_path.read_text())
    action = torch.as_tensor(read_columns(args.dataset, ["action"])["action"], dtype=torch.float32).reshape(-1)
    labels = steering_labels(action, config["steering_scale"], bin_edges(config["num_bins"]))
    if len(labels) < MIN_FRAMES:
        raise UsageError(
            f"--dataset {args.dataset} has {len(labels)} frame(s); temperature scaling needs at least {MIN_FRAMES} "
            "validation frames to fit one (a few frames give any temperature): pass a larger validation split"
        )
    if len(labels.unique()) < 2:
        raise UsageError(
            f"--dataset {args.dataset}: all {len(labels)} frames are of one steering class ({int(labels[0])}); a "
            "temperature fitted on them only sharpens the confidence: pass a validation split with varied steering"
        )


def fit_problem(temperature: float) -> str | None:
    """Why a fitted temperature must not be written: it sits at a bound of the search (the frames do not pin it)."""
    from caril_policy.uncertainty import TEMPERATURE_BOUNDS

    low, high = TEMPERATURE_BOUNDS
    if not low * 1.01 < temperature < high / 1.01:
        return (
            f"the fitted temperature {temperature:.4f} is the search's bound ({low:g}..{high:g}): the validation "
            "frames do not determine it (the head is right, or wrong, on nearly all of them); nothing written: "
            "calibrate on a larger, varied validation split"
        )
    return None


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


def main(argv: list[str] | None = None) -> int:
    args, _ = parse_and_validate(build_parser(), argv, validate)
    from lerobot.datasets import LeRobotDataset

    from caril_policy.evaluation.arms import load_policy
    from caril_policy.evaluation.uncertainty_quality import calibration, predict_frames
    from caril_policy.uncertainty import fit_temperature

    loaded = load_policy(args.checkpoint, args.device)
    frames = predict_frames(loaded, LeRobotDataset(f"local/{args.dataset.name}", root=args.dataset), mc_passes=2)
    temperature = fit_temperature(frames["logits"], frames["label"])
    before, after = (
        calibration(frames["logits"], frames["label"]),
        calibration(frames["logits"], frames["label"], temperature),
    )
    print(
        f"temperature {temperature:.4f} on {len(frames['label'])} frames of {args.dataset}: "
        f"NLL {before['nll']:.4f} -> {after['nll']:.4f}, ECE {before['ece']:.4f} -> {after['ece']:.4f}, "
        f"Brier {before['brier']:.4f} -> {after['brier']:.4f}"
    )
    problem = fit_problem(temperature)
    if problem is not None:
        print(f"caril-calibrate: {problem}", file=sys.stderr)
        return 1
    if args.write:
        print(f"wrote correction_temperature={temperature:.4f} to {write_temperature(args.checkpoint, temperature)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
