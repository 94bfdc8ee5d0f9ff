"""``caril-calibrate``: temperature scaling of a checkpoint's classification head on a validation set.

    caril-calibrate --checkpoint outputs/train/checkpoints/last/pretrained_model --dataset data/val --write

fits the temperature T that minimises the NLL of ``softmax(logits / T)`` on the labelled frames of
``--dataset`` (never the test split), prints ECE / NLL / Brier before and after, and with ``--write``
stores T as ``correction_temperature`` in the checkpoint's ``config.json``, which the correction then uses.
"""

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from caril_policy.cli_support import UsageError, parse_and_validate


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
    if not (args.checkpoint / "config.json").is_file():
        raise UsageError(f"--checkpoint {args.checkpoint}: no config.json there (give a pretrained_model directory)")
    if not (args.dataset / "meta" / "info.json").is_file():
        raise UsageError(f"--dataset {args.dataset}: no LeRobot dataset there")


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

    from caril_policy.evaluation.closed_loop.arms import load_policy
    from caril_policy.evaluation.offline.uncertainty_quality import calibration, predict_frames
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
    if args.write:
        print(f"wrote correction_temperature={temperature:.4f} to {write_temperature(args.checkpoint, temperature)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
