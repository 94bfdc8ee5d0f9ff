"""``caril-eval``: the paper's experiment for trained checkpoints, written as report.md and results.json.

    caril-eval --train-dir outputs/demo/train --output outputs/demo/eval

evaluates the first (early) and last (final) checkpoints of a lerobot-train run: offline metrics on the
prepared test split, then closed-loop trials per condition and route with and without correction.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from caril_policy.caril_metadata import caril_metadata_path, read_caril_metadata
from caril_policy.cli_support import UsageError, parse_and_validate
from caril_policy.evaluation.conditions import CONDITIONS, DEFAULT_CONDITIONS, check_conditions
from caril_policy.evaluation.route_metrics import DEFAULT_POINTS
from caril_policy.json_values import to_jsonable
from caril_policy.sim.driving_env import DEFAULT_INITIAL_OFFSET
from caril_policy.sim.roads import TOWNS, check_town_and_route

if TYPE_CHECKING:
    from caril_policy.configuration_caril import CarilConfig

# torch, LeRobot and the experiment load inside the functions that use them: --help answers at once.
TEST_ROUTES = ("straight", "one_turn", "two_turn")
IMAGE_PREFIX = "observation.images."
# Env settings taken from the training data's collection record when it has them.
RECORDED_WORLD = {"speed": "speed", "policy_frequency": "fps", "lane_margin": "lane_margin"}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="caril-eval", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    source = parser.add_argument_group("what to evaluate")
    source.add_argument("--train-dir", type=Path, help="a lerobot-train output_dir: its first and last checkpoints")
    source.add_argument(
        "--checkpoint", action="append", default=[], help="a pretrained_model dir or Hub repo id (repeatable)"
    )
    source.add_argument("--test-dataset", type=Path, help="prepared test split (default: beside the training split)")
    world = parser.add_argument_group("the test world")
    world.add_argument("--town", default="town_b", help=f"test town, one of {list(TOWNS)} (default town_b)")
    world.add_argument("--routes", default=",".join(TEST_ROUTES), help="comma-separated routes")
    world.add_argument(
        "--conditions", default=",".join(DEFAULT_CONDITIONS), help=f"comma-separated, from {list(CONDITIONS)}"
    )
    world.add_argument("--trials", type=int, default=10, help="trials per route and mode (paper: 10)")
    world.add_argument("--seed", type=int, default=0, help="seed of the first trial; trial i uses seed + i")
    world.add_argument(
        "--initial-offset", type=float, default=DEFAULT_INITIAL_OFFSET, help="max spawn offset from the lane centre [m]"
    )
    parser.add_argument("--n-points", type=int, default=DEFAULT_POINTS, help="resampled points per curve")
    parser.add_argument("--device", default="cpu", help="torch device for the policy")
    parser.add_argument("--output", type=Path, default=Path("outputs/eval"), help="output directory")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output directory")
    return parser


def _split(text: str) -> list[str]:
    return [item.strip() for item in text.split(",") if item.strip()]


def resolve_checkpoints(args) -> dict[str, str]:
    """Checkpoint name -> path: the first and last of ``--train-dir`` and every ``--checkpoint``."""
    checkpoints = {}
    if args.train_dir is not None:
        steps = sorted(p for p in (args.train_dir / "checkpoints").glob("[0-9]*") if (p / "pretrained_model").is_dir())
        if not steps:
            raise UsageError(
                f"no checkpoints under {args.train_dir / 'checkpoints'} (is it a lerobot-train output_dir?)"
            )
        for step in dict.fromkeys([steps[0], steps[-1]]):
            checkpoints[f"step_{int(step.name)}"] = str(step / "pretrained_model")
    for path in args.checkpoint:
        checkpoints[Path(path).parent.name if Path(path).name == "pretrained_model" else Path(path).name] = path
    if not checkpoints:
        raise UsageError("give --train-dir or at least one --checkpoint")
    return checkpoints


def training_dataset_root(checkpoint: str) -> Path | None:
    """The local root of the dataset a checkpoint was trained on, from its train_config.json."""
    config = Path(checkpoint) / "train_config.json"
    if not config.is_file():
        return None
    root = json.loads(config.read_text()).get("dataset", {}).get("root")
    return Path(root) if root else None


def test_world(config: CarilConfig, town: str, initial_offset: float, data_root: Path | None) -> dict:
    """Env keyword arguments matching what a policy was trained on: its camera, image size and steering
    range, and the recorded speed, control rate and lane margin when the training data has them."""
    key = config.image_feature_key
    if not key.startswith(IMAGE_PREFIX):
        raise UsageError(f"the policy drives from {key!r}; the driving world provides {IMAGE_PREFIX}<camera>")
    if config.steering_range_rad is None:
        raise UsageError("the checkpoint records no steering_range_rad; it was not trained on a caril-collect dataset")
    _, height, width = config.image_features[key].shape
    world = {
        "town": town,
        "camera": key.removeprefix(IMAGE_PREFIX),
        "image_size": (height, width),
        "steering_range": config.steering_range_rad,
        "initial_offset": initial_offset,
    }
    if data_root is not None and caril_metadata_path(data_root).is_file():
        meta = read_caril_metadata(data_root)
        collection = meta.get("collection") or meta.get("source", {}).get("collection") or {}
        world |= {name: collection[key] for name, key in RECORDED_WORLD.items() if key in collection}
    return world


def validate(args) -> dict:
    """Everything the run needs, checked before any work starts."""
    from caril_policy.configuration_caril import CarilConfig
    from caril_policy.evaluation.experiment import Protocol

    if args.trials <= 0:
        raise UsageError(f"--trials must be positive, got {args.trials}")
    if args.n_points < 10:
        raise UsageError(f"--n-points must be at least 10, got {args.n_points}")
    if args.initial_offset < 0:
        raise UsageError(f"--initial-offset must be >= 0, got {args.initial_offset}")
    routes, conditions = _split(args.routes), _split(args.conditions)
    if not routes:
        raise UsageError("--routes is empty")
    try:
        for route in routes:
            check_town_and_route(args.town, route)
        conditions = check_conditions(conditions)
    except ValueError as error:
        raise UsageError(str(error)) from error
    if args.output.exists() and not args.overwrite:
        raise UsageError(f"{args.output} exists; pass --overwrite to replace it")
    if args.output.exists() and not (args.output / "results.json").is_file():
        raise UsageError(f"{args.output} is not a caril-eval output (no results.json); --overwrite only replaces those")
    checkpoints = resolve_checkpoints(args)
    final = list(checkpoints.values())[-1]
    data_root = training_dataset_root(final)
    worlds = [
        test_world(CarilConfig.from_pretrained(p), args.town, args.initial_offset, data_root)
        for p in checkpoints.values()
    ]
    if any(world != worlds[0] for world in worlds):
        raise UsageError(f"the checkpoints were trained for different worlds: {worlds}")
    test_root = args.test_dataset or (data_root.parent / "test" if data_root is not None else None)
    if test_root is None or not (test_root / "meta" / "info.json").is_file():
        raise UsageError(f"no test split at {test_root}; pass --test-dataset <prepared>/test")
    return {
        "checkpoints": checkpoints,
        "protocol": Protocol(worlds[0], tuple(routes), args.trials, args.seed, tuple(conditions), args.n_points),
        "test_root": test_root,
    }


def run(args, plan: dict) -> dict:
    """Run the experiment and write results.json, trials.csv, figures and report.md under --output."""
    import pandas as pd
    from lerobot.datasets import LeRobotDataset

    from caril_policy.evaluation.experiment import MODES, Protocol, condition_results, load_checkpoint, run_checkpoint
    from caril_policy.evaluation.offline_metrics import offline_metrics, predict_dataset
    from caril_policy.evaluation.report import write_report

    output = args.output.with_name(args.output.name + ".partial")  # the old output stays until this one is done
    shutil.rmtree(output, ignore_errors=True)
    output.mkdir(parents=True)
    started = time.perf_counter()
    test_set = LeRobotDataset(repo_id=f"local/{plan['test_root'].name}", root=plan["test_root"])
    protocol: Protocol = plan["protocol"]
    runs, checkpoint_results, trials = [], {}, {}
    for name, path in plan["checkpoints"].items():
        loaded = load_checkpoint(path, args.device)
        predictions = predict_dataset(loaded[0], loaded[1], test_set)
        classification = offline_metrics(predictions, loaded[0].config.num_bins, loaded[0].config.steering_scale)
        rows, trials = run_checkpoint(name, loaded, protocol, output / "trials")
        runs += rows
        frame = pd.DataFrame(rows)
        checkpoint_results[name] = {
            "path": path,
            "classification": classification,
            "conditions": {c.name: condition_results(frame[frame["condition"] == c.name]) for c in protocol.conditions},
        }
    final_name = list(plan["checkpoints"])[-1]
    final = checkpoint_results[final_name]
    pd.DataFrame(runs).to_csv(output / "trials.csv", index=False)
    headline = protocol.conditions[0].name
    results = {
        "setup": {
            "checkpoints": plan["checkpoints"],
            "final_checkpoint": final_name,
            "test_dataset": str(plan["test_root"]),
            "world": {**protocol.world, "image_size": list(protocol.world["image_size"])},
            "routes": list(protocol.routes),
            "trials": protocol.trials,
            "seeds": protocol.seeds,
            "conditions": {c.name: c.description for c in protocol.conditions},
            "headline_condition": headline,
            "n_points": protocol.n_points,
            "modes": list(MODES.values()),
        },
        "classification": final["classification"],
        **final["conditions"][headline],
        "conditions": final["conditions"],
        "checkpoints": checkpoint_results,
        "seconds": round(time.perf_counter() - started, 1),
    }
    tau = loaded[0].config.correction_tau
    figures = write_figures(trials, final, final_name, tau, output / "figures")
    (output / "results.json").write_text(json.dumps(to_jsonable(results), indent=2, allow_nan=False) + "\n")
    write_report(results, figures, output / "report.md")
    if args.output.exists():
        shutil.rmtree(args.output)
    output.rename(args.output)
    return results


def write_figures(trials: dict, final: dict, name: str, tau: float, directory: Path) -> dict[str, Path]:
    """Trajectories and confidence plots per condition, the confusion matrix and a camera GIF."""
    from caril_policy.evaluation.experiment import MODES
    from caril_policy.evaluation.plots import (
        plot_confidence,
        plot_confusion_matrix,
        plot_trajectories,
        write_camera_gif,
    )

    figures = {
        "confusion_matrix": plot_confusion_matrix(
            final["classification"]["confusion_matrix"], directory / "confusion_matrix.png"
        )
    }
    conditions = dict.fromkeys(condition for condition, _, _ in trials)
    for condition in conditions:
        routes = {}
        for (c, route, mode), value in trials.items():
            if c == condition:
                routes.setdefault(route, {})[mode] = value
        figures[f"trajectories_{condition}"] = plot_trajectories(
            routes, f"{name}, {condition}: trajectories", directory / f"trajectories_{condition}.png"
        )
        first = {route: modes[MODES[True]].trials[0] for route, modes in routes.items()}
        figures[f"confidence_{condition}"] = plot_confidence(
            first,
            tau,
            f"{name}, {condition}: confidence and correction case (with correction)",
            directory / f"confidence_{condition}.png",
        )
        last_route = list(routes)[-1]
        figures[f"camera_{condition}_{last_route}"] = write_camera_gif(
            first[last_route], directory / f"camera_{condition}_{last_route}.gif"
        )
    return figures


def main(argv: list[str] | None = None) -> int:
    args, plan = parse_and_validate(build_parser(), argv, validate)
    results = run(args, plan)
    print(f"report: {args.output / 'report.md'}\nresults: {args.output / 'results.json'} ({results['seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
