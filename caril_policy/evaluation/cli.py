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
import json
import shutil
import sys
import time
from pathlib import Path

from caril_policy.cli_support import UsageError, parse_and_validate
from caril_policy.evaluation.closed_loop.arm_names import (
    ARM_NAMES,
    DEFAULT_ARMS,
    HANDOVER,
    HANDOVER_SCORES,
    MC_PASSES,
    SHARED_RUN,
    handover_name,
)
from caril_policy.evaluation.closed_loop.conditions import CONDITIONS, DEFAULT_CONDITIONS, check_conditions
from caril_policy.evaluation.closed_loop.handover import DEFAULT_HOLD, RANDOM_SCORE
from caril_policy.evaluation.closed_loop.route_metrics import DEFAULT_POINTS
from caril_policy.json_values import to_jsonable
from caril_policy.sim.roads import TOWNS
from caril_policy.sim.scenarios import DISTRIBUTIONS
from caril_policy.sim.world import World

# torch, LeRobot and the experiment load inside the functions that use them: --help answers at once.
IMAGE_PREFIX = "observation.images."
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
    source.add_argument("--mc-passes", type=int, default=MC_PASSES, help="MC-dropout passes")
    handover = parser.add_argument_group("hand-over to the expert (arms handover:<score>:<rate>)")
    handover.add_argument(
        "--handover-scores",
        default="",
        help=f"comma-separated scores from {[s for s in HANDOVER_SCORES if s != RANDOM_SCORE]}; adds a hand-over arm "
        "per score and rate, and the random baseline at the same rates (needs --val-dataset)",
    )
    handover.add_argument("--handover-rates", default="0.05,0.1,0.2", help="target intervention rates")
    handover.add_argument("--handover-hold", type=int, default=DEFAULT_HOLD, help="steps the expert drives at least")
    handover.add_argument(
        "--handover-conditions", default="held_out", help="conditions the hand-over arms run in (comma-separated)"
    )
    source.add_argument(
        "--arms", default=",".join(DEFAULT_ARMS), help=f"comma-separated, from {list(ARM_NAMES)} (default: %(default)s)"
    )
    world = parser.add_argument_group("the test scenarios")
    world.add_argument(
        "--conditions", default=",".join(DEFAULT_CONDITIONS), help=f"comma-separated, from {list(CONDITIONS)}"
    )
    world.add_argument(
        "--scenarios", type=int, default=30, help=f"scenarios per condition of a distribution ({list(DISTRIBUTIONS)})"
    )
    world.add_argument("--town", default="town_b", help=f"the paper suite's town, one of {list(TOWNS)}")
    world.add_argument("--trials", type=int, default=10, help="the paper suite's trials per route (paper: 10)")
    world.add_argument("--seed", type=int, default=0, help="base seed of the scenarios")
    parser.add_argument("--n-points", type=int, default=DEFAULT_POINTS, help="resampled points per curve")
    parser.add_argument("--device", default="cpu", help="torch device for the policy")
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        help="closed-loop processes (each runs whole arm x run jobs with one torch thread; the results do not "
        "depend on it). 2 on a 2-core machine: the closed loop ~1.6x faster",
    )
    parser.add_argument("--output", type=Path, default=Path("outputs/eval"), help="output directory")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output directory")
    return parser


def _split(text: str) -> list[str]:
    return [item.strip() for item in text.split(",") if item.strip()]


def _train_dir_checkpoints(train_dir: Path, which: str) -> dict[str, str]:
    steps = sorted(
        (p for p in (train_dir / "checkpoints").glob("[0-9]*") if (p / "pretrained_model").is_dir()),
        key=lambda p: int(p.name),
    )
    if not steps:
        raise UsageError(f"no checkpoints under {train_dir / 'checkpoints'} (is it a lerobot-train output_dir?)")
    chosen = [steps[-1]] if which == "last" else list(dict.fromkeys([steps[0], steps[-1]]))
    return {f"step_{int(step.name)}": str(step / "pretrained_model") for step in chosen}


def resolve_runs(args) -> dict[str, dict[str, str]]:
    """Run name -> checkpoint label -> path, for every ``--train-dir`` and ``--checkpoint``; every run
    must have the same checkpoint labels (so checkpoints pool across runs)."""
    runs: dict[str, dict[str, str]] = {}

    def add(name: str, checkpoints: dict[str, str]) -> None:
        unique = name
        while unique in runs:
            unique += "_"
        runs[unique] = checkpoints

    for train_dir in args.train_dir:
        add(train_dir.resolve().name, _train_dir_checkpoints(train_dir, args.checkpoints))
    for path in args.checkpoint:  # a missing one is named by CarilConfig.from_pretrained in validate()
        add(Path(path).parent.name if Path(path).name == "pretrained_model" else Path(path).name, {"final": path})
    if not runs:
        raise UsageError("give at least one --train-dir or --checkpoint")
    labels = {tuple(checkpoints) for checkpoints in runs.values()}
    if len(labels) > 1:
        raise UsageError(f"the runs have different checkpoints {sorted(labels)}; evaluate runs of the same length")
    return runs


def trained_world(config) -> World:
    """The world a checkpoint's training data were recorded in (carried in its config), with the
    policy's camera, image size and steering range, and no step limit but the route's own."""
    key = config.image_feature_key
    if not key.startswith(IMAGE_PREFIX):
        raise UsageError(f"the policy drives from {key!r}; the driving world provides {IMAGE_PREFIX}<camera>")
    if config.steering_range_rad is None:
        raise UsageError("the checkpoint records no steering_range_rad; it was not trained on a caril-collect dataset")
    return config.trained_world(fallback=World())


def training_dataset_root(checkpoint: str) -> Path | None:
    """The local root of the dataset a checkpoint was trained on, from its train_config.json."""
    config = Path(checkpoint) / "train_config.json"
    if not config.is_file():
        return None
    root = json.loads(config.read_text()).get("dataset", {}).get("root")
    return Path(root) if root else None


def validate(args) -> dict:
    """Everything the run needs, checked before any work starts."""
    from caril_policy.configuration_caril import CarilConfig
    from caril_policy.evaluation.closed_loop.arms import check_arms
    from caril_policy.evaluation.closed_loop.experiment import Protocol

    for name, value, low in (
        ("--trials", args.trials, 1),
        ("--scenarios", args.scenarios, 1),
        ("--n-points", args.n_points, 10),
        ("--workers", args.workers, 1),
    ):
        if value < low:
            raise UsageError(f"{name} must be at least {low}, got {value}")
    if args.town not in TOWNS:
        raise UsageError(f"unknown town {args.town!r}; valid choices: {', '.join(TOWNS)}")
    try:
        conditions = check_conditions(_split(args.conditions))
        arms = check_arms(_split(args.arms) + handover_arms(args))
        handover_conditions = tuple(c.name for c in check_conditions(_split(args.handover_conditions)))
    except ValueError as error:
        raise UsageError(str(error)) from error
    if args.handover_hold < 1:
        raise UsageError(f"--handover-hold must be at least 1, got {args.handover_hold}")
    if handover_arms(args) and set(handover_conditions) - {c.name for c in conditions}:
        raise UsageError(f"--handover-conditions {list(handover_conditions)} must be among --conditions")
    if not conditions or not arms:
        raise UsageError("--conditions and --arms must name at least one each")
    if args.output.exists() and not args.overwrite:
        raise UsageError(f"{args.output} exists; pass --overwrite to replace it")
    if args.output.exists() and not (args.output / "results.json").is_file():
        raise UsageError(f"{args.output} is not a caril-eval output (no results.json); --overwrite only replaces those")
    runs = resolve_runs(args)
    if args.mc_passes < 2:
        raise UsageError(f"--mc-passes must be at least 2, got {args.mc_passes}")
    baselines = _baseline_runs(args, runs)
    offline_sets = _offline_sets(args)
    for arm in arms:
        missing = {
            "validation": args.val_dataset is None,
            "ensemble": len(runs) < 2,
            "regression_only": not baselines,
        }.get(arm.needs, False)
        if missing:
            raise UsageError(
                f"the {arm.name} arm needs "
                + {
                    "validation": "--val-dataset",
                    "ensemble": "at least two training runs",
                    "regression_only": "--regression-only-dir",
                }[arm.needs]
            )
    paths = [path for checkpoints in runs.values() for path in checkpoints.values()]
    worlds = {trained_world(CarilConfig.from_pretrained(p)) for p in paths}
    if len(worlds) > 1:
        raise UsageError(f"the checkpoints were trained for different worlds: {sorted(map(str, worlds))}")
    data_root = training_dataset_root(paths[-1])
    test_root = args.test_dataset or (data_root.parent / "test" if data_root is not None else None)
    if test_root is None or not (test_root / "meta" / "info.json").is_file():
        raise UsageError(f"no test split at {test_root}; pass --test-dataset <prepared>/test")
    protocol = Protocol(
        world=worlds.pop(),
        arms=tuple(arm.name for arm in arms),
        conditions=tuple(conditions),
        scenarios=args.scenarios,
        seed=args.seed,
        paper_town=args.town,
        paper_trials=args.trials,
        n_points=args.n_points,
        arm_conditions={arm.name: handover_conditions for arm in arms if arm.name.startswith(HANDOVER + ":")},
    )
    for name, root in {"--val-dataset": args.val_dataset, **offline_sets}.items():
        if root is not None and not (root / "meta" / "info.json").is_file():
            raise UsageError(f"{name}: no LeRobot dataset at {root}")
    return {
        "runs": runs,
        "protocol": protocol,
        "test_root": test_root,
        "val_root": args.val_dataset,
        "offline_sets": offline_sets,
        "baselines": baselines,
    }


def handover_arms(args) -> list[str]:
    """The hand-over arms of ``--handover-scores`` x ``--handover-rates``, plus the random baseline."""
    scores = _split(args.handover_scores)
    if not scores:
        return []
    try:
        rates = [float(rate) for rate in _split(args.handover_rates)]
    except ValueError:
        raise UsageError(f"--handover-rates must be numbers, got {args.handover_rates!r}") from None
    return [handover_name(score, rate) for score in [*scores, RANDOM_SCORE] for rate in rates]


def _offline_sets(args) -> dict[str, Path]:
    sets = {}
    for item in args.offline_set:
        name, _, directory = item.partition("=")
        if not name or not directory or name in ("test", *sets):
            raise UsageError(f"--offline-set wants NAME=DIR with a new name other than 'test', got {item!r}")
        sets[name] = Path(directory)
    return sets


def _baseline_runs(args, runs: dict) -> dict[str, dict[str, str]]:
    """Run name -> checkpoint label -> path of the regression-only runs, aligned with ``runs``."""
    if not args.regression_only_dir:
        return {}
    if len(args.regression_only_dir) != len(runs):
        raise UsageError(
            f"give one --regression-only-dir per training run ({len(runs)}), got {len(args.regression_only_dir)}"
        )
    labels = list(next(iter(runs.values())))
    baselines = {}
    for run, directory in zip(runs, args.regression_only_dir, strict=True):
        checkpoints = _train_dir_checkpoints(directory, args.checkpoints)
        if list(checkpoints) != labels:
            raise UsageError(f"{directory} has checkpoints {list(checkpoints)}, the CARIL runs {labels}")
        baselines[run] = checkpoints
    return baselines


def _dataset(root: Path):
    from lerobot.datasets import LeRobotDataset

    return LeRobotDataset(repo_id=f"local/{root.name}", root=root)


def evaluate_checkpoint(label: str, plan: dict, args, output: Path, keep: bool) -> dict:
    """Offline metrics and every arm's closed-loop trials for one checkpoint label of every run."""
    import pandas as pd
    from tqdm import tqdm

    from caril_policy.evaluation.analysis.statistics import adjust_pairs
    from caril_policy.evaluation.closed_loop.arms import ArmContext, arm_spec, load_policy
    from caril_policy.evaluation.closed_loop.experiment import condition_results
    from caril_policy.evaluation.closed_loop.job_pool import Job, run_jobs
    from caril_policy.evaluation.offline.offline_metrics import offline_metrics, run_spread
    from caril_policy.evaluation.offline.uncertainty_quality import (
        ensemble_frames,
        failure_prediction,
        offline_quality,
        predict_frames,
        thresholds,
    )

    protocol = plan["protocol"]
    loaded = {run: load_policy(paths[label], args.device) for run, paths in plan["runs"].items()}
    baselines = {run: load_policy(paths[label], args.device) for run, paths in plan["baselines"].items()}
    sets = {"test": _dataset(plan["test_root"])} | {name: _dataset(root) for name, root in plan["offline_sets"].items()}
    frames = {
        run: {name: predict_frames(policy, data, args.mc_passes) for name, data in sets.items()}
        for run, policy in loaded.items()
    }
    validation = (
        {run: predict_frames(policy, _dataset(plan["val_root"]), args.mc_passes) for run, policy in loaded.items()}
        if plan["val_root"] is not None
        else None
    )
    config = next(iter(loaded.values())).policy.config
    quality = offline_quality(frames, validation, bin_width=2.0 / config.num_bins)
    classification = {
        run: offline_metrics(f["test"], policy.policy.config.num_bins, policy.policy.config.steering_scale)
        for (run, f), policy in zip(frames.items(), loaded.values(), strict=True)
    }
    members = tuple(loaded.values())
    validation_scores = None
    if validation:
        ensemble = (
            {"ensemble_std": ensemble_frames(list(validation.values()))["ensemble_std"]} if len(loaded) > 1 else {}
        )
        validation_scores = {run: frames | ensemble for run, frames in validation.items()}
    first = next(iter(loaded))
    contexts = {
        run: ArmContext(
            policy,
            runs=members,
            temperature=quality["temperature"][run] if validation else None,
            baselines={"regression_only": baselines[run]} if baselines else {},
            mc_passes=args.mc_passes,
            validation=validation_scores[run] if validation_scores else None,
            hold=args.handover_hold,
        )
        for run, policy in loaded.items()
    }
    jobs = [
        Job(index, run, arm, source=first if run == SHARED_RUN else run, keep=keep and run in (first, SHARED_RUN))
        for arm in protocol.arms
        for index, run in ([(len(loaded), SHARED_RUN)] if arm_spec(arm).shared else enumerate(loaded))
    ]
    with tqdm(total=len(jobs), desc=f"closed loop {label}", unit="arm x run") as bar:
        results = run_jobs(jobs, contexts, protocol, label, output / "trials", args.workers, bar.update)
    rows = [row for new_rows, _, _ in results for row in new_rows]
    steps = [step for _, new_steps, _ in results for step in new_steps]
    kept = {key: trials for _, _, new_kept in results for key, trials in new_kept.items()}
    frame = pd.DataFrame(rows)
    limits = thresholds(validation) | ({SHARED_RUN: thresholds(validation)[first]} if validation else {})
    return {
        "rows": frame,
        "kept": kept,
        "tau": config.correction_tau,
        "results": {
            "classification": classification,
            "classification_spread": run_spread(classification),
            "calibration": quality["calibration"],
            "uncertainty": quality["uncertainty"],
            "temperature": quality["temperature"],
            "failure_prediction": failure_prediction(pd.concat(steps, ignore_index=True), limits),
            "conditions": adjust_pairs(
                {
                    c.name: condition_results(frame[frame["condition"] == c.name], protocol.arms, c)
                    for c in protocol.conditions
                }
            ),
        },
    }


def run(args, plan: dict) -> dict:
    """Run the experiment and write results.json, trials.csv, figures and report.md under --output."""
    import pandas as pd

    from caril_policy.evaluation.closed_loop.arms import arm_spec
    from caril_policy.evaluation.reporting.figures import write_figures
    from caril_policy.evaluation.reporting.report import write_report

    output = args.output.with_name(args.output.name + ".partial")  # the old output stays until this one is done
    shutil.rmtree(output, ignore_errors=True)
    output.mkdir(parents=True)
    started = time.perf_counter()
    protocol = plan["protocol"]
    labels = list(next(iter(plan["runs"].values())))
    evaluated = {label: evaluate_checkpoint(label, plan, args, output, keep=label == labels[-1]) for label in labels}
    pd.concat([e["rows"] for e in evaluated.values()], ignore_index=True).to_csv(output / "trials.csv", index=False)
    checkpoints = {label: e["results"] for label, e in evaluated.items()}
    final = checkpoints[labels[-1]]
    headline = next((c.name for c in protocol.conditions if c.suite == "paper"), protocol.conditions[0].name)
    first_run = next(iter(plan["runs"]))
    handover_condition = next(
        (c.name for c in protocol.conditions if any(protocol.runs_in(a, c) for a in protocol.arm_conditions)), None
    )
    results = {
        "setup": {
            "runs": plan["runs"],
            "n_training_runs": len(plan["runs"]),
            "regression_only_runs": plan["baselines"],
            "checkpoints": labels,
            "final_checkpoint": labels[-1],
            "test_dataset": str(plan["test_root"]),
            "val_dataset": None if plan["val_root"] is None else str(plan["val_root"]),
            "offline_sets": {name: str(root) for name, root in plan["offline_sets"].items()},
            "mc_passes": args.mc_passes,
            "world": protocol.world.to_dict(),
            "scenarios_per_condition": protocol.scenarios,
            "paper_suite": {"town": protocol.paper_town, "trials_per_route": protocol.paper_trials},
            "seed": protocol.seed,
            "conditions": {c.name: c.description for c in protocol.conditions},
            "headline_condition": headline,
            "handover_condition": handover_condition,
            "handover_hold_steps": args.handover_hold,
            "n_points": protocol.n_points,
            "distributions": {name: vars(d) for name, d in DISTRIBUTIONS.items()},
        },
        "arms": {name: arm_spec(name).description for name in protocol.arms},
        "n_training_runs": len(plan["runs"]),
        "classification": final["classification"][first_run],
        **{k: final[k] for k in ("classification_spread", "calibration", "uncertainty", "failure_prediction")},
        **{k: final["conditions"][headline][k] for k in ("routes", "overall", "paired")},
        "handover": final["conditions"][handover_condition]["handover"] if handover_condition else {},
        "conditions": final["conditions"],
        "checkpoints": checkpoints,
    }
    last = evaluated[labels[-1]]
    figures = write_figures(results, last["kept"], protocol, last["tau"], output / "figures")
    (output / "results.json").write_text(json.dumps(to_jsonable(results), indent=2, allow_nan=False) + "\n")
    write_report(results, figures, output / "report.md")
    if args.output.exists():
        shutil.rmtree(args.output)
    output.rename(args.output)
    return {"results": results, "seconds": round(time.perf_counter() - started, 1)}


def main(argv: list[str] | None = None) -> int:
    args, plan = parse_and_validate(build_parser(), argv, validate)
    outcome = run(args, plan)
    print(f"report: {args.output / 'report.md'}\nresults: {args.output / 'results.json'} ({outcome['seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
