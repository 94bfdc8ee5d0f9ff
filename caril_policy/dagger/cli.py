"""``caril-dagger``: confidence-triggered data aggregation against behaviour cloning and DAgger at equal
numbers of expert labels, from one trained checkpoint, with lerobot-train doing the training.

    caril-dagger --checkpoint outputs/demo/train/seed_1 --checkpoint outputs/demo/train/seed_2 \\
        --dataset outputs/demo/prepared/train --val-dataset outputs/demo/val --output outputs/dagger

See :mod:`caril_policy.dagger.rounds` for a round's stages and the output layout and
:mod:`caril_policy.dagger.strategies` for the strategies. Writes ``results.json``, ``report.md`` and
``dagger.png`` (departures against expert labels) into ``--output``. An interrupted run keeps every
finished stage; the same command with ``--resume`` continues it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from caril_policy.caril_metadata import read_caril_metadata
from caril_policy.cli_support import HelpFormatter, UsageError, parse_and_validate
from caril_policy.dagger.rounds import Settings
from caril_policy.evaluation.closed_loop.arm_names import MC_PASSES
from caril_policy.evaluation.closed_loop.handover import DEFAULT_HOLD

DEFAULT_STRATEGIES = "bc,dagger,confidence:one_minus_max_p"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="caril-dagger",
        description=(
            "Rounds of: drive new training-distribution roads, label the states a strategy picks with the "
            "expert, append them to the training LeRobotDataset (provenance columns dagger.*), continue "
            "training with lerobot-train, evaluate. Compares bc, dagger and confidence:<score> at equal labels."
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
        "--strategies", default=DEFAULT_STRATEGIES, help="comma-separated: bc, dagger, confidence:<score>"
    )
    parser.add_argument("--rounds", type=int, default=2, help="rounds per strategy")
    parser.add_argument("--labels-per-round", type=int, default=500, help="expert labels each round may add")
    parser.add_argument("--scenarios-per-round", type=int, default=8, help="new roads driven each round")
    parser.add_argument("--steps-per-round", type=int, default=300, help="lerobot-train steps each round")
    parser.add_argument("--distribution", default="train", help="scenario distribution of the rounds' roads")
    parser.add_argument("--eval-condition", default="held_out", help="condition of caril-eval to evaluate in")
    parser.add_argument("--eval-scenarios", type=int, default=30, help="evaluation scenarios (the same each round)")
    parser.add_argument("--handover-rate", type=float, default=0.1, help="target hand-over rate (validation quantile)")
    parser.add_argument("--handover-hold", type=int, default=DEFAULT_HOLD, help="steps the expert drives at least")
    parser.add_argument("--mc-passes", type=int, default=MC_PASSES, help="MC-dropout passes (the mc_std score)")
    parser.add_argument("--max-steps", type=int, default=None, help="step limit per episode (default: the route's)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the roads, evaluation scenarios and training")
    return parser


def _run(path: Path) -> tuple[str, Path]:
    """(run name, pretrained_model directory) of a ``--checkpoint``: a lerobot-train output_dir is named by
    its directory, a pretrained_model directory by its own name or, inside an output_dir, by that one's."""
    if (path / "checkpoints" / "last" / "pretrained_model").is_dir():
        return path.resolve().name, path / "checkpoints" / "last" / "pretrained_model"
    if not (path / "config.json").is_file():
        raise UsageError(f"--checkpoint {path}: neither a pretrained_model directory nor a lerobot-train output_dir")
    if not (path / "train_config.json").is_file():
        raise UsageError(f"--checkpoint {path} has no train_config.json (lerobot-train writes one per checkpoint)")
    resolved = path.resolve()
    inside = resolved.name == "pretrained_model" and resolved.parent.parent.name == "checkpoints"
    return (resolved.parents[2].name if inside else resolved.name), path


def _runs(paths: list[Path]) -> list[tuple[str, Path]]:
    runs = [_run(path) for path in paths]
    names = [name for name, _ in runs]
    if len(set(names)) != len(names):
        raise UsageError(f"two --checkpoint runs have the same name ({', '.join(names)}); give distinct directories")
    return runs


def collection_noise(meta: dict, dataset: Path) -> dict:
    """The DART noise the dataset (its ``meta/caril.json``: ``meta``) was recorded with; ``bc`` drives with it."""
    collection = meta.get("source", {}).get("collection") or meta.get("collection")
    if not collection or "noise" not in collection:
        raise UsageError(f"--dataset {dataset}: its meta/caril.json records no caril-collect noise settings")
    return collection["noise"]


def _settings(args) -> tuple[Settings, dict]:
    from caril_policy.configuration_caril import CarilConfig
    from caril_policy.dagger.strategies import parse_strategy
    from caril_policy.evaluation.checkpoints import training_dataset_root
    from caril_policy.evaluation.closed_loop.conditions import CONDITIONS
    from caril_policy.sim import DISTRIBUTIONS

    runs = _runs(args.checkpoint)
    try:
        strategies = tuple(dict.fromkeys(s.strip() for s in args.strategies.split(",") if s.strip()))
        parsed = [parse_strategy(s) for s in strategies]
    except ValueError as error:
        raise UsageError(str(error)) from None
    if not strategies:
        raise UsageError("--strategies names none")
    for flag, value in (
        ("--rounds", args.rounds),
        ("--labels-per-round", args.labels_per_round),
        ("--scenarios-per-round", args.scenarios_per_round),
        ("--steps-per-round", args.steps_per_round),
        ("--eval-scenarios", args.eval_scenarios),
        ("--handover-hold", args.handover_hold),
        ("--max-steps", 1 if args.max_steps is None else args.max_steps),
    ):
        if value < 1:
            raise UsageError(f"{flag} must be at least 1, got {value}")
    if args.mc_passes < 2:
        raise UsageError(f"--mc-passes must be at least 2, got {args.mc_passes}")
    if not 0.0 < args.handover_rate < 1.0:
        raise UsageError(f"--handover-rate must be in (0, 1), got {args.handover_rate}")
    if args.distribution not in DISTRIBUTIONS:
        raise UsageError(f"unknown --distribution {args.distribution!r}; valid: {', '.join(DISTRIBUTIONS)}")
    suites = [name for name, c in CONDITIONS.items() if c.suite != "paper"]
    if args.eval_condition not in suites:
        raise UsageError(f"unknown --eval-condition {args.eval_condition!r}; valid: {', '.join(suites)}")
    if any(s.driver == "handover" for s in parsed) and args.val_dataset is None:
        raise UsageError("the confidence strategies need --val-dataset (their hand-over threshold)")
    dataset = args.dataset or training_dataset_root(str(runs[0][1]))
    if dataset is None:
        raise UsageError(f"{runs[0][1]}'s train_config.json names no dataset.root; pass --dataset")
    for flag, root in (("--dataset", dataset), ("--val-dataset", args.val_dataset)):
        if root is not None and not (root / "meta" / "info.json").is_file():
            raise UsageError(f"{flag}: no LeRobot dataset at {root}")
    try:
        meta = read_caril_metadata(dataset)
    except FileNotFoundError as error:
        raise UsageError(f"--dataset: {error}") from None
    for _, checkpoint in runs:
        trained_at = CarilConfig.from_pretrained(checkpoint).steering_range_rad
        if meta["steering_range_rad"] != trained_at:
            raise UsageError(
                f"--dataset {dataset} (steering range {meta['steering_range_rad']} rad) is not the data of "
                f"{checkpoint} (trained at {trained_at} rad)"
            )
    settings = Settings(
        runs=tuple((name, str(checkpoint.resolve())) for name, checkpoint in runs),
        dataset=str(dataset.resolve()),
        val_dataset=str(args.val_dataset.resolve()) if args.val_dataset else None,
        strategies=strategies,
        rounds=args.rounds,
        budget=args.labels_per_round,
        scenarios_per_round=args.scenarios_per_round,
        steps=args.steps_per_round,
        distribution=args.distribution,
        eval_condition=args.eval_condition,
        eval_scenarios=args.eval_scenarios,
        handover_rate=args.handover_rate,
        hold=args.handover_hold,
        mc_passes=args.mc_passes,
        max_steps=args.max_steps,
        seed=args.seed,
    )
    _check_output(args, settings)
    return settings, collection_noise(meta, dataset)


def _check_output(args, settings: Settings) -> None:
    output, saved = args.output, args.output / "settings.json"
    if args.resume and args.overwrite:
        raise UsageError("--resume and --overwrite exclude each other")
    if args.resume:
        if not saved.is_file():
            raise UsageError(f"--resume: no caril-dagger run at {output}")
        previous = json.loads(saved.read_text())
        current = settings.to_dict()
        differences = [f"{k}: {previous.get(k)!r} -> {v!r}" for k, v in current.items() if previous.get(k) != v]
        if differences:
            raise UsageError(
                f"--resume: {output} was run with other settings ({'; '.join(differences)}); repeat them, "
                "or pass --overwrite to start over"
            )
    elif output.exists() and any(output.iterdir()):
        if not args.overwrite:
            raise UsageError(f"--output {output} exists; pass --resume to continue it or --overwrite to replace it")
        if not saved.is_file():
            raise UsageError(f"--output {output} is not a caril-dagger output (no settings.json); not replacing it")


def _timing(output: Path, resumed: bool, started: float) -> dict:
    """Wall seconds of the run over all its invocations (a resumed run adds to the previous results')."""
    previous = output / "results.json"
    timing = {"seconds": 0.0, "invocations": 0}
    if resumed and previous.is_file():
        timing = json.loads(previous.read_text())["timing"]
    return {
        "seconds": round(timing["seconds"] + time.perf_counter() - started, 1),
        "invocations": timing["invocations"] + 1,
    }


def main(argv: list[str] | None = None) -> int:
    from caril_policy.caril_metadata import write_text_atomic
    from caril_policy.dagger.comparison import FIGURE, collect_results, findings, plot_curves, report
    from caril_policy.dagger.rounds import run_rounds
    from caril_policy.json_values import to_jsonable

    args, (settings, noise) = parse_and_validate(build_parser(), argv, _settings)
    output: Path = args.output
    if args.overwrite and output.exists():
        shutil.rmtree(output)
    output.mkdir(parents=True, exist_ok=True)
    write_text_atomic(output / "settings.json", json.dumps(settings.to_dict(), indent=2))
    started = time.perf_counter()
    try:
        run_rounds(settings, output, noise)
    except KeyboardInterrupt:
        print(f"\ninterrupted: finished stages stay in {output}; rerun the same command with --resume", file=sys.stderr)
        return 130
    results = collect_results(settings, output) | {"timing": _timing(output, args.resume, started)}
    write_text_atomic(output / "results.json", json.dumps(to_jsonable(results), indent=2))
    plot_curves(results, output / FIGURE)
    write_text_atomic(output / "report.md", report(results, FIGURE))
    print("\n".join(findings(results)))
    print(f"report:  {output / 'report.md'}\nresults: {output / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
