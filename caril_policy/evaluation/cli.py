"""``caril-eval``: the closed-loop experiment for trained runs, written as report.md and results.json.

    caril-eval --train-dir outputs/demo/train/seed_1 --train-dir outputs/demo/train/seed_2 \\
        --output outputs/demo/eval

Each ``--train-dir`` is one training run (a lerobot-train output_dir); its last checkpoint (and its
first with ``--checkpoints first,last``) is evaluated. Offline: the classification report on the
prepared test split. Closed loop: every arm (``--arms``) drives every condition's scenarios (the
same for every arm and run); results are per run and pooled, with intervals and paired tests.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from caril_policy.cli_support import UsageError
from caril_policy.evaluation.closed_loop.arm_names import (
    ARM_NAMES,
    DEFAULT_ARMS,
    HANDOVER_SCORES,
    MC_PASSES,
)
from caril_policy.evaluation.closed_loop.conditions import AXES, CONDITIONS, DEFAULT_CONDITIONS
from caril_policy.evaluation.closed_loop.handover import DEFAULT_HOLD, DEFAULT_RATES, RANDOM_SCORE
from caril_policy.evaluation.closed_loop.route_metrics import DEFAULT_POINTS
from caril_policy.executor import add_executor_arguments
from caril_policy.sim.roads import TOWNS
from caril_policy.sim.scenarios import DISTRIBUTIONS

CHECKPOINT_CHOICES = ("last", "first,last")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="caril-eval", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    source = parser.add_argument_group("what to evaluate")
    source.add_argument(
        "--train-dir",
        type=Path,
        action="append",
        default=[],
        help="a lerobot-train output_dir (repeatable: one per run)",
    )
    source.add_argument(
        "--checkpoint", action="append", default=[], help="a pretrained_model dir (repeatable: one run each)"
    )
    source.add_argument(
        "--checkpoints", default="last", choices=CHECKPOINT_CHOICES, help="which checkpoints of each --train-dir"
    )
    source.add_argument("--test-dataset", type=Path, help="prepared test split (default: beside the training split)")
    source.add_argument(
        "--val-dataset",
        type=Path,
        help="labelled in-distribution frames (e.g. caril-collect --scenarios train --seed 1): temperature "
        "scaling and the score thresholds are fitted on it",
    )
    source.add_argument(
        "--offline-set",
        action="append",
        default=[],
        metavar="NAME=DIR",
        help="a labelled shifted test set for the offline uncertainty metrics (repeatable), e.g. held_out=DIR",
    )
    source.add_argument(
        "--regression-only-dir",
        type=Path,
        action="append",
        default=[],
        help="a lerobot-train run with --policy.classification_loss_weight=0 (repeatable, one per run, in the "
        "order of --train-dir), for the regression_only arm",
    )
    source.add_argument(
        "--policy",
        action="append",
        default=[],
        metavar="NAME=TRAIN_DIR",
        help="a LeRobot policy's lerobot-train output_dir (e.g. act=outputs/train_act/seed_1) as the arm NAME, its "
        "last checkpoint (repeatable: one per run, in the order of --train-dir; another NAME adds another arm)",
    )
    source.add_argument("--mc-passes", type=int, default=MC_PASSES, help="MC-dropout passes")
    handover = parser.add_argument_group("hand-over to the expert (arms handover:<score>:<rate>)")
    handover.add_argument(
        "--handover-scores",
        default="",
        help=f"comma-separated scores from {[s for s in HANDOVER_SCORES if s != RANDOM_SCORE]}; adds a hand-over arm "
        "per score and rate, and the random baseline at the same rates (needs --val-dataset); the curves' ends, the "
        "regression arm (the ensemble for ensemble_std) and the expert, drive there too if --arms lacks them",
    )
    handover.add_argument(
        "--handover-rates",
        default=",".join(f"{rate:g}" for rate in DEFAULT_RATES),
        help="the threshold sweep: target intervention rates on the validation frames, in (0, 1) "
        "(default: %(default)s)",
    )
    handover.add_argument("--handover-hold", type=int, default=DEFAULT_HOLD, help="steps the expert drives at least")
    handover.add_argument(
        "--handover-conditions", default="held_out", help="conditions the hand-over arms run in (comma-separated)"
    )
    source.add_argument(
        "--arms", default=",".join(DEFAULT_ARMS), help=f"comma-separated, from {list(ARM_NAMES)} (default: %(default)s)"
    )
    source.add_argument(
        "--improved-correction",
        type=Path,
        metavar="TUNE_RESULTS",
        help="results.json of a caril-eval --scenario-stream tune run with the candidate rules among its arms: "
        "the rule it chose is the arm caril_improved (docs/evaluation.md)",
    )
    world = parser.add_argument_group("the test scenarios")
    world.add_argument(
        "--conditions",
        default=",".join(DEFAULT_CONDITIONS),
        help=f"comma-separated: named conditions {list(CONDITIONS)}, shift axes {list(AXES)} (every level, "
        "0 = nominal) or single levels <axis>:<level> (docs/evaluation.md)",
    )
    world.add_argument(
        "--scenarios", type=int, default=30, help=f"scenarios per condition of a distribution ({list(DISTRIBUTIONS)})"
    )
    world.add_argument("--town", default="town_b", help=f"the paper suite's town, one of {list(TOWNS)}")
    world.add_argument("--trials", type=int, default=10, help="the paper suite's trials per route (paper: 10)")
    world.add_argument("--seed", type=int, default=0, help="base seed of the scenarios")
    world.add_argument(
        "--scenario-stream",
        default="eval",
        help="eval (the evaluation) or tune: scenarios of their own, never evaluation ones, for choices made before "
        "the evaluation (which correction rule to evaluate; docs/evaluation.md)",
    )
    parser.add_argument("--n-points", type=int, default=DEFAULT_POINTS, help="resampled points per curve")
    parser.add_argument("--device", default="cpu", help="torch device for the policy")
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        help="closed-loop processes (each runs whole arm x run jobs with one torch thread; the results do not "
        "depend on it). 2 on a 2-core machine: the closed loop ~1.6x faster",
    )
    add_executor_arguments(parser)
    parser.add_argument("--output", type=Path, default=Path("outputs/eval"), help="output directory")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output directory")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # The command's one deferred import: torch, LeRobot and the stages load after parsing (--help answers at once).
    from caril_policy.evaluation.pipeline import run_pipeline
    from caril_policy.evaluation.plan import build_plan

    try:
        plan = build_plan(**vars(args))
    except UsageError as error:
        parser.error(str(error))
    outcome = run_pipeline(plan)
    print(f"report: {args.output / 'report.md'}\nresults: {args.output / 'results.json'} ({outcome['seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
