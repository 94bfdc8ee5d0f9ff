"""``caril-calibrate``: temperature scaling of a checkpoint's classification head on a validation set.

    caril-calibrate --checkpoint outputs/train/checkpoints/last/pretrained_model --dataset data/val --write

fits the temperature T that minimises the NLL of ``softmax(logits / T)`` on the labelled frames of
``--dataset`` (never the test split), prints ECE / NLL / Brier before and after, and with ``--write``
stores T as ``correction_temperature`` in the checkpoint's ``config.json``, which the correction then uses.
"""

import argparse
import sys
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


def main(argv: list[str] | None = None) -> int:
    args, _ = parse_and_validate(build_parser(), argv, validate)
    # The command's one deferred import: torch and LeRobot load after parsing (--help answers at once).
    from caril_policy.evaluation.offline import temperature as fitting

    fitted = fitting.fit_checkpoint_temperature(args.checkpoint, args.dataset, args.device)
    temperature, before, after = fitted["temperature"], fitted["before"], fitted["after"]
    print(
        f"temperature {temperature:.4f} on {fitted['frames']} frames of {args.dataset}: "
        f"NLL {before['nll']:.4f} -> {after['nll']:.4f}, ECE {before['ece']:.4f} -> {after['ece']:.4f}, "
        f"Brier {before['brier']:.4f} -> {after['brier']:.4f}"
    )
    if args.write:
        written = fitting.write_temperature(args.checkpoint, temperature)
        print(f"wrote correction_temperature={temperature:.4f} to {written}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
