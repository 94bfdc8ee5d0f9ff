"""``caril-calibrate``: temperature scaling of a checkpoint's classification head on a validation set.

    caril-calibrate --checkpoint outputs/train/checkpoints/last/pretrained_model --dataset data/val --write

fits the temperature T that minimises the NLL of ``softmax(logits / T)`` on the labelled frames of
``--dataset`` (never the test split), prints ECE / NLL / Brier before and after, and with ``--write``
stores T as ``correction_temperature`` in the checkpoint's ``config.json``, which the correction then uses.
A validation set of fewer than 50 frames or of one steering class is refused before any work, and a T at the
search's bound (the frames do not determine it) is never written (exit code 1).

    caril-calibrate --checkpoint ... --dataset data/val --rule learned_gate --write

also fits that correction rule's parameter on the same frames, at the fitted temperature (the disagreement
gate's threshold, the learned gate's coefficients; see :mod:`caril_policy.correction_fit`) and with ``--write``
makes it the checkpoint's ``correction_rule``, so ``select_action`` (and ``lerobot-eval``) use it.
"""

import argparse
import sys
from pathlib import Path

from caril_policy.cli_support import UsageError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="caril-calibrate", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--checkpoint", type=Path, required=True, help="a pretrained_model directory")
    parser.add_argument("--dataset", type=Path, required=True, help="a labelled LeRobotDataset (validation frames)")
    parser.add_argument(
        "--write", action="store_true", help="store the fitted temperature in the checkpoint's config.json"
    )
    parser.add_argument(
        "--rule",
        help="disagreement, blend or learned_gate: also fit this correction rule on the frames and (with --write) "
        "make it the checkpoint's rule",
    )
    parser.add_argument("--device", default="cpu", help="torch device")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # The command's one deferred import: torch and LeRobot load after parsing (--help answers at once).
    from caril_policy.evaluation.offline import temperature as fitting

    try:
        fitting.check_inputs(args.checkpoint, args.dataset, args.rule)
    except UsageError as error:
        parser.error(str(error))
    try:
        fitted = fitting.fit_checkpoint_temperature(args.checkpoint, args.dataset, args.device, args.rule)
    except ValueError as error:  # a rule the frames cannot fit (one class): nothing written
        print(f"caril-calibrate: --rule {args.rule}: {error}; nothing written", file=sys.stderr)
        return 1
    temperature, before, after = fitted["temperature"], fitted["before"], fitted["after"]
    print(
        f"temperature {temperature:.4f} on {fitted['frames']} frames of {args.dataset}: "
        f"NLL {before['nll']:.4f} -> {after['nll']:.4f}, ECE {before['ece']:.4f} -> {after['ece']:.4f}, "
        f"Brier {before['brier']:.4f} -> {after['brier']:.4f}"
    )
    problem = fitting.fit_problem(temperature)
    if problem is not None:
        print(f"caril-calibrate: {problem}", file=sys.stderr)
        return 1
    if args.rule is not None:
        print(f"correction rule {args.rule}: {fitted['rule']}")
    if args.write:
        written = fitting.write_temperature(args.checkpoint, temperature, fitted.get("rule"))
        print(f"wrote correction_temperature={temperature:.4f} to {written}")
        if args.rule is not None:
            print(f"wrote correction_rule={args.rule} and its parameters to {written}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
