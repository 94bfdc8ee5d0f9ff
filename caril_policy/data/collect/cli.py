"""``caril-collect``: DART-style expert demonstrations in the driving env -> a LeRobotDataset v3.

Each step executes ``clip(expert_action + OU noise, -1, 1)`` (Ornstein-Uhlenbeck, ``--noise-theta``
/ ``--noise-sigma``, ``dt = 1 / fps``) and labels the frame with the expert's action at the visited
state (``info["expert_action"]`` returned with that observation), so the data shows the expert
recovering from the states its noisy execution drifts into. Episodes start at a random lateral
offset / heading (``--initial-offset`` / ``--initial-heading``; the env clips the offset so the car
starts inside its lane) and end at the goal, off the lane, or after ``--max-steps``.

Every (town, route, repeat) episode has its own seed, derived from ``--seed`` and its name (not
from the order it runs in), recorded in the plan and in ``meta/caril.json``: the same seed and
settings give the same dataset whatever ``--workers`` is.

Steering range and label scale are chosen from the label distribution (the paper's x4 scale would
clip most recovery labels here): ``--steering-range auto`` runs short pilots of the same noise
process at a tiny image size and picks the smallest multiple of 5 degrees (at most the expert's own
maximum steering angle) whose pilot saturates at most ``--range-max-saturated`` of the expert
steering angles; after recording, ``--steering-scale auto`` takes ``choose_steering_scale`` (from
``caril_policy.steering``) on the recorded labels. Both are written to ``meta/caril.json``
(``steering_range_rad``, ``steering_scale``), never into the data: ``action`` stays in action units.

Workers write their own shards (one finalized LeRobotDataset per episode, see
:mod:`caril_policy.data.collect.shards`), so an interrupted run keeps every finished episode and
``--resume`` records only the missing ones; LeRobot's ``aggregate_datasets`` then merges the shards
in plan order into ``--output``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from highway_env.vehicle.kinematics import Vehicle

from caril_policy.cli_support import HelpFormatter, UsageError, parse_and_validate
from caril_policy.data.collect.collection_plan import plan_differences
from caril_policy.data.collect.shards import Staging, is_complete_collection, staging_dir_for
from caril_policy.data.collect.steering_range import PILOT_IMAGE_SIZE, RANGE_STEP_DEG
from caril_policy.data.lerobot_io import looks_like_dataset_dir
from caril_policy.data.metadata import DEFAULT_NUM_BINS, STORAGES
from caril_policy.executor import Executor, add_executor_arguments, connect, executor_from_args
from caril_policy.output_lock import OutputLockedError, lock_output, unlock_output
from caril_policy.sim import CAMERAS, DISTRIBUTIONS, MAX_STEERING_ANGLE, PALETTES, ROUTE_NAMES, TOWNS
from caril_policy.sim.world import IMAGE_SIDES, World

DEFAULT_TOWNS = ("town_a", "town_b")
DEFAULT_ROUTES = ("mixed", "straight", "one_turn", "two_turn")
WORLD = World()  # the defaults of the world's settings


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="caril-collect",
        description=(
            "Record DART-style expert demonstrations in the CARIL driving env (expert + OU noise "
            "executed, expert action at the visited state as label) into a LeRobotDataset v3 with "
            "the camera as PNG in parquet (or MP4 video) and a meta/caril.json holding the steering range and "
            "label scale."
        ),
        formatter_class=HelpFormatter,
    )
    where = parser.add_argument_group("where")
    where.add_argument("--output", required=True, type=Path, help="root of the dataset to write")
    where.add_argument("--repo-id", default=None, help="dataset repo id (default: local/<output dir name>)")
    where.add_argument("--overwrite", action="store_true", help="replace an existing output (and any staging)")
    where.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run from its staging directory <output>.collecting (same settings)",
    )
    what = parser.add_argument_group("what")
    what.add_argument("--towns", default=None, help=f"comma-separated towns (default {','.join(DEFAULT_TOWNS)})")
    what.add_argument("--routes", default=None, help=f"comma-separated routes (default {','.join(DEFAULT_ROUTES)})")
    what.add_argument(
        "--scenarios",
        default=None,
        help="record random roads of this scenario distribution (e.g. train) instead of the towns' routes: "
        "--episodes scenarios, one episode each",
    )
    what.add_argument("--episodes", type=int, default=10, help="episodes per (town, route), or scenarios")
    what.add_argument("--max-steps", type=int, default=None, help="step limit per episode (default: the env's)")
    what.add_argument("--image-size", default=str(WORLD.image_size[0]), help="camera image size: N (square) or HxW")
    what.add_argument("--camera", default=WORLD.camera, help="camera: front or bev")
    what.add_argument(
        "--storage", default="png", choices=list(STORAGES), help="camera frames as PNG in parquet or MP4 video"
    )
    what.add_argument("--palette", default=WORLD.palette, help="colour palette of the world")
    what.add_argument("--speed", type=float, default=WORLD.speed, help="vehicle speed [m/s]")
    what.add_argument(
        "--fps", type=int, default=WORLD.policy_frequency, help="policy frequency of the env = dataset fps"
    )
    what.add_argument(
        "--lane-margin",
        type=float,
        default=WORLD.lane_margin,
        help="extra metres beyond the lane edge before an episode ends off-road",
    )
    noise = parser.add_argument_group("noise and starts")
    noise.add_argument("--noise-theta", type=float, default=WORLD.disturbance_theta, help="OU mean reversion [1/s]")
    noise.add_argument(
        "--noise-sigma",
        type=float,
        default=0.15,
        help="OU noise scale [action units / sqrt(s)]; 0 = pure expert (0.3 leaves the lane in most episodes)",
    )
    noise.add_argument(
        "--initial-offset",
        type=float,
        default=WORLD.initial_offset,
        help="max |lateral| spawn offset [m] (clipped to the lane)",
    )
    noise.add_argument("--initial-heading", type=float, default=5.0, help="max |heading| spawn offset [deg]")
    noise.add_argument("--seed", type=int, default=0, help="base seed; each episode's seed derives from it")
    labels = parser.add_argument_group("steering range and label scale")
    labels.add_argument(
        "--steering-range",
        default="auto",
        help="steering angle of action +-1 in degrees, or 'auto' (pilot runs; see --range-max-saturated)",
    )
    labels.add_argument(
        "--range-max-saturated",
        type=float,
        default=0.01,
        help="auto range: max share of pilot expert angles beyond the range",
    )
    labels.add_argument("--pilot-episodes", type=int, default=2, help="auto range: pilot episodes per (town, route)")
    labels.add_argument(
        "--steering-scale", default="auto", help="label scale the policy applies, or 'auto' (choose_steering_scale)"
    )
    labels.add_argument(
        "--scale-max-saturated", type=float, default=0.02, help="auto scale: max share of labels the scale clips"
    )
    speed = parser.add_argument_group("throughput")
    speed.add_argument("--workers", type=int, default=2, help="recording processes")
    speed.add_argument(
        "--image-writer-threads", type=int, default=1, help="PNG-encoding threads per worker (0: inline)"
    )
    add_executor_arguments(parser)
    return parser


def _parse_list(text: str, valid: tuple[str, ...] | list[str], what: str) -> list[str]:
    items = [s.strip() for s in text.split(",") if s.strip()]
    if not items:
        raise UsageError(f"--{what} is empty")
    unknown = [s for s in items if s not in valid]
    if unknown:
        raise UsageError(f"unknown {what[:-1]}(s) {', '.join(unknown)}; valid: {', '.join(valid)}")
    if len(set(items)) != len(items):
        raise UsageError(f"--{what} names a {what[:-1]} twice")
    return items


def _parse_image_size(text: str) -> tuple[int, int]:
    parts = text.lower().split("x")
    try:
        values = [int(p) for p in parts]
    except ValueError:
        raise UsageError(f"--image-size must be N or HxW, got {text!r}") from None
    if len(values) == 1:
        values = values * 2
    if len(values) != 2 or any(v <= 0 for v in values):
        raise UsageError(f"--image-size must be positive: N or HxW, got {text!r}")
    low, high = IMAGE_SIDES
    if not all(low <= v <= high for v in values):
        raise UsageError(f"--image-size sides must be from {low} to {high}, got {text!r}")
    return values[0], values[1]


def _parse_auto_or_float(text: str, name: str, low: float, high: float) -> str | float:
    if text.strip().lower() == "auto":
        return "auto"
    try:
        value = float(text)
    except ValueError:
        raise UsageError(f"--{name} must be 'auto' or a number, got {text!r}") from None
    if not (math.isfinite(value) and low < value <= high):
        raise UsageError(f"--{name} must be in ({low:g}, {high:g}], got {text!r}")
    return value


def resolve_config(args: argparse.Namespace) -> dict[str, Any]:
    """Validate the command line; the returned config fixes the data (it is the plan's identity)."""

    if args.scenarios is not None:
        if args.towns is not None or args.routes is not None:
            raise UsageError("--scenarios records random roads; it excludes --towns and --routes")
        if args.scenarios not in DISTRIBUTIONS:
            raise UsageError(f"unknown scenario distribution {args.scenarios!r}; valid: {', '.join(DISTRIBUTIONS)}")
        towns, routes = [args.scenarios], []
    else:
        towns = _parse_list(args.towns or ",".join(DEFAULT_TOWNS), list(TOWNS), "towns")
        routes = _parse_list(args.routes or ",".join(DEFAULT_ROUTES), list(ROUTE_NAMES), "routes")
    if args.episodes <= 0:
        raise UsageError(f"--episodes must be positive, got {args.episodes}")
    if args.max_steps is not None and args.max_steps <= 0:
        raise UsageError(f"--max-steps must be positive, got {args.max_steps}")
    image_size = _parse_image_size(args.image_size)
    if args.camera not in CAMERAS:
        raise UsageError(f"unknown camera {args.camera!r}; valid: {', '.join(CAMERAS)}")
    if args.palette not in PALETTES:
        raise UsageError(f"unknown palette {args.palette!r}; valid: {', '.join(PALETTES)}")
    if not (math.isfinite(args.speed) and 0 < args.speed <= Vehicle.MAX_SPEED):
        raise UsageError(f"--speed must be in (0, {Vehicle.MAX_SPEED}] m/s, got {args.speed}")
    if args.fps <= 0:
        raise UsageError(f"--fps must be positive, got {args.fps}")
    for name in ("lane_margin", "noise_theta", "noise_sigma", "initial_offset", "initial_heading"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value >= 0):
            raise UsageError(f"--{name.replace('_', '-')} must be a non-negative number, got {value}")
    if args.seed < 0:
        raise UsageError(f"--seed must be non-negative, got {args.seed}")
    max_deg = math.degrees(MAX_STEERING_ANGLE)
    steering_range = _parse_auto_or_float(args.steering_range, "steering-range", 0.0, 90.0)
    steering_scale = _parse_auto_or_float(args.steering_scale, "steering-scale", 0.0, 100.0)
    for name in ("range_max_saturated", "scale_max_saturated"):
        value = getattr(args, name)
        if not 0.0 <= value < 1.0:
            raise UsageError(f"--{name.replace('_', '-')} must be in [0, 1), got {value}")
    if args.pilot_episodes <= 0:
        raise UsageError(f"--pilot-episodes must be positive, got {args.pilot_episodes}")
    if args.workers <= 0:
        raise UsageError(f"--workers must be positive, got {args.workers}")
    if args.image_writer_threads < 0:
        raise UsageError(f"--image-writer-threads must be >= 0, got {args.image_writer_threads}")
    repo_id = args.repo_id or f"local/{args.output.resolve().name}"
    return {
        "repo_id": repo_id,
        "towns": towns,
        "routes": routes,
        "scenarios": args.scenarios,
        "episodes_per_route": args.episodes,
        "max_steps": args.max_steps,
        "image_size": list(image_size),
        "camera": args.camera,
        "storage": args.storage,
        "palette": args.palette,
        "speed": args.speed,
        "fps": args.fps,
        "lane_margin": args.lane_margin,
        "noise": {
            "process": "ornstein-uhlenbeck",
            "theta": args.noise_theta,
            "sigma": args.noise_sigma,
            "dt": 1.0 / args.fps,
        },
        "initial_offset_m": args.initial_offset,
        "initial_heading_deg": args.initial_heading,
        "seed": args.seed,
        "steering_range": steering_range,
        "range_max_saturated": args.range_max_saturated,
        "range_step_deg": RANGE_STEP_DEG,
        "range_cap_deg": max_deg,
        "pilot_episodes_per_route": args.pilot_episodes,
        "pilot_image_size": list(PILOT_IMAGE_SIZE),
        "steering_scale": steering_scale,
        "scale_max_saturated": args.scale_max_saturated,
        "num_bins": DEFAULT_NUM_BINS,
        "workers": args.workers,
        "image_writer_threads": args.image_writer_threads,
    }


def check_output(args: argparse.Namespace, config: dict[str, Any]) -> Staging:
    """Errors for the output / staging state; returns the staging directory. Holds the output's lock
    (:func:`~caril_policy.output_lock.lock_output`) from here on: one caril-collect per ``--output``."""
    output: Path = args.output
    try:
        lock_output(output)
    except OutputLockedError as error:
        raise UsageError(
            f"--output {output} is being written right now by another caril-collect (pid {error.pid}); wait for it "
            "to finish (or stop it, then --resume), or choose another --output"
        ) from None
    try:
        return _check_output_state(args, config)
    except BaseException:
        unlock_output(output)
        raise


def _check_output_state(args: argparse.Namespace, config: dict[str, Any]) -> Staging:
    output: Path = args.output
    staging = Staging(staging_dir_for(output))
    if output.exists() and not output.is_dir():
        raise UsageError(f"--output {output} is a file")
    if args.resume and args.overwrite:
        raise UsageError("--resume and --overwrite exclude each other")
    output_used = output.exists() and any(output.iterdir())
    if args.resume:
        if not staging.exists():
            if output_used and looks_like_dataset_dir(output):
                raise UsageError(f"--resume: {output} is already complete (no interrupted run to resume)")
            raise UsageError(f"--resume: no interrupted collection at {staging.root}")
        differences = plan_differences(staging.read_plan(), config)
        if differences:
            raise UsageError(
                f"--resume: the interrupted run at {staging.root} used other settings ("
                + "; ".join(differences)
                + "); repeat its settings, or pass --overwrite to start over"
            )
        if output_used and not is_complete_collection(output):
            raise UsageError(f"--resume: {output} exists; remove it or pass --overwrite to start over")
        return staging
    if output_used:
        if not args.overwrite:
            raise UsageError(f"--output {output} exists; pass --overwrite to replace it")
        if not looks_like_dataset_dir(output):
            raise UsageError(f"--output {output} exists and is not a LeRobot dataset; refusing to replace it")
    if staging.root.exists() and not args.overwrite:
        raise UsageError(
            f"an interrupted collection exists at {staging.root}; pass --resume to continue it "
            "or --overwrite to start over"
        )
    return staging


def _validate(args: argparse.Namespace) -> tuple[dict[str, Any], Staging, Executor]:
    executor = executor_from_args(args)
    config = resolve_config(args)
    staging = check_output(args, config)
    connect(executor)
    return config, staging, executor


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args, (config, staging, executor) = parse_and_validate(build_parser(), argv, _validate)
    # The command's one deferred import: LeRobot and the recording load after parsing (--help answers at once).
    from caril_policy.data.collect.runner import collect

    try:
        return collect(config, staging, args.output, args.overwrite, args.resume, argv, executor)
    finally:
        unlock_output(args.output)


if __name__ == "__main__":
    sys.exit(main())
