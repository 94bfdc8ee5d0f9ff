"""``caril-dagger``: data aggregation on a target road distribution (deployment on new roads) with bc, DAgger,
HG-DAgger, confidence-chosen and random labels at equal numbers of expert labels, from trained checkpoints,
with lerobot-train doing the training.

    caril-dagger --checkpoint outputs/demo/train/seed_1 --checkpoint outputs/demo/train/seed_2 \\
        --dataset outputs/demo/prepared/train --val-dataset outputs/demo/val --target held_out --output outputs/dagger

See :mod:`caril_policy.dagger.rounds` for a round's stages and the output layout and
:mod:`caril_policy.dagger.strategies` for the strategies. Writes ``results.json``, ``report.md`` and
``dagger.png`` / ``dagger_burden.png`` (departures against expert labels / the expert's burden) into
``--output``. An interrupted run keeps every
finished stage; the same command with ``--resume`` continues it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from caril_policy.cli_support import HelpFormatter, UsageError
from caril_policy.evaluation.closed_loop.arm_names import MC_PASSES
from caril_policy.evaluation.closed_loop.handover import DEFAULT_HOLD
from caril_policy.executor import add_executor_arguments

DEFAULT_STRATEGIES = "bc,dagger,hg_dagger:one_minus_max_p,confidence:one_minus_max_p,random"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="caril-dagger",
        description=(
            "Rounds of: drive roads of the target distribution (its adapt stream), label the states a strategy "
            "picks with the expert (and their mirrored copies), append them to the training LeRobotDataset "
            "(provenance columns dagger.*), train on the aggregate with lerobot-train, evaluate on the target's "
            "evaluation scenarios (never driven in a round). Compares the strategies at equal labels."
        ),
        formatter_class=HelpFormatter,
    )
    parser.add_argument(
        "--checkpoint",
        required=True,
        type=Path,
        action="append",
        help="a starting policy (repeat it for several training runs of the same data): a pretrained_model "
        "directory or a lerobot-train output_dir (its last checkpoint)",
    )
    parser.add_argument(
        "--dataset",
        type=Path,
        default=None,
        help="their training split (default: dataset.root of the first one's train_config)",
    )
    parser.add_argument("--val-dataset", type=Path, default=None, help="validation frames for the hand-over threshold")
    parser.add_argument("--output", required=True, type=Path, help="directory of the run")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing caril-dagger output")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run (same settings)")
    parser.add_argument(
        "--strategies",
        default=DEFAULT_STRATEGIES,
        help="comma-separated, of: bc, dagger, hg_dagger:<score>, confidence:<score>, random",
    )
    parser.add_argument("--rounds", type=int, default=2, help="rounds per strategy")
    parser.add_argument("--labels-per-round", type=int, default=500, help="expert labels each round may add")
    parser.add_argument("--scenarios-per-round", type=int, default=8, help="new roads driven each round")
    parser.add_argument(
        "--label-copies",
        type=int,
        default=1,
        help="times each round's labels (with their mirrored copies) join the aggregate: their weight in "
        "lerobot-train's uniform sampling (LeRobot 0.6.1's sampler takes no weights); the labels count once",
    )
    parser.add_argument(
        "--target",
        default="held_out",
        help="the condition deployed on (rounds drive its adapt stream, evaluation its eval stream): a condition "
        "or <axis>:<level> of caril-eval (e.g. curvature:3); nominal: rounds on the training distribution",
    )
    parser.add_argument(
        "--training",
        default="from_scratch",
        help="from_scratch or warm_start: each round trains on the whole aggregate, a fresh network with the base "
        "run's recipe, or from the last checkpoint at --warm-start-lr for --warm-start-epochs passes",
    )
    parser.add_argument(
        "--steps-per-round",
        type=int,
        default=None,
        help="training steps per round (default: from_scratch the base run's, at least one pass over the data; "
        "warm_start --warm-start-epochs passes)",
    )
    parser.add_argument("--warm-start-lr", type=float, default=1e-4, help="warm_start's learning rate")
    parser.add_argument("--warm-start-epochs", type=float, default=2.0, help="warm_start's passes over the aggregate")
    parser.add_argument(
        "--eval-scenarios", type=int, default=30, help="the target's evaluation scenarios (the same each round)"
    )
    parser.add_argument("--handover-rate", type=float, default=0.1, help="target hand-over rate (validation quantile)")
    parser.add_argument("--handover-hold", type=int, default=DEFAULT_HOLD, help="steps the expert drives at least")
    parser.add_argument("--mc-passes", type=int, default=MC_PASSES, help="MC-dropout passes (the mc_std score)")
    parser.add_argument("--max-steps", type=int, default=None, help="step limit per episode (default: the route's)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the roads, evaluation scenarios and training")
    add_executor_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # The command's one deferred import: torch, LeRobot, the rounds and the comparison load after parsing.
    from caril_policy.dagger import runner

    try:
        settings, noise, executor = runner.build_settings(**vars(args))
    except UsageError as error:
        parser.error(str(error))
    return runner.run_dagger(
        settings, noise, args.output, overwrite=args.overwrite, resume=args.resume, executor=executor
    )


if __name__ == "__main__":
    sys.exit(main())
