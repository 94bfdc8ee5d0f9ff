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
:mod:`caril_policy.data.shards`), so an interrupted run keeps every finished episode and
``--resume`` records only the missing ones; LeRobot's ``aggregate_datasets`` then merges the shards
in plan order into ``--output``.
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
import shutil
import signal
import sys
import time
import warnings
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

from caril_policy.data.cli import HelpFormatter
from caril_policy.data.lerobot_io import (
    cache_task_index,
    dataset_problem,
    hf_datasets_cache,
    lerobot_speedups,
    looks_like_dataset_dir,
    quiet_datasets,
    read_columns,
    remove_dataset_dir,
)
from caril_policy.data.metadata import (
    ACTION_KEY,
    CARIL_META_FORMAT,
    COLUMN_DOCS,
    DEFAULT_NUM_BINS,
    EXECUTED_ACTION_KEY,
    EXPERT_STEERING_KEY,
    LANE_KEY,
    POSE_KEY,
    PROGRESS_KEY,
    build_task,
    image_key,
    label_summary,
    raw_features,
    read_caril_metadata,
    write_caril_metadata,
)
from caril_policy.data.shards import Staging, staging_dir_for
from caril_policy.steering import SCALE_CANDIDATES, choose_steering_scale

DEFAULT_TOWNS = ("town_a", "town_b")
DEFAULT_ROUTES = ("mixed", "straight", "one_turn", "two_turn")
RANGE_STEP_DEG = 5.0
PILOT_IMAGE_SIZE = (16, 16)
NOISE_STREAM = 0x0DA7  # extra entropy word: the noise generator of an episode
TEST_INTERRUPT_ENV = "CARIL_COLLECT_TEST_INTERRUPT"
# Settings that do not change the data, so a resumed run may change them.
NON_PLAN_KEYS = ("workers", "image_writer_threads")


class UsageError(ValueError):
    """Bad input, reported before any work starts."""


# ----------------------------------------------------------------------------------------------
# command line


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="caril-collect",
        description=(
            "Record DART-style expert demonstrations in the CARIL driving env (expert + OU noise "
            "executed, expert action at the visited state as label) into a LeRobotDataset v3 with "
            "PNG images in parquet and a meta/caril.json holding the steering range and label scale."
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
    what.add_argument("--towns", default=",".join(DEFAULT_TOWNS), help="comma-separated towns")
    what.add_argument("--routes", default=",".join(DEFAULT_ROUTES), help="comma-separated routes")
    what.add_argument("--episodes", type=int, default=10, help="episodes per (town, route)")
    what.add_argument("--max-steps", type=int, default=None, help="step limit per episode (default: the env's)")
    what.add_argument("--image-size", default="64", help="camera image size: N (square) or HxW")
    what.add_argument("--camera", default="front", help="camera: front or bev")
    what.add_argument("--palette", default="default", help="colour palette of the world")
    what.add_argument("--speed", type=float, default=8.0, help="vehicle speed [m/s]")
    what.add_argument("--fps", type=int, default=10, help="policy frequency of the env = dataset fps")
    what.add_argument(
        "--lane-margin",
        type=float,
        default=0.0,
        help="extra metres beyond the lane edge before an episode ends off-road",
    )
    noise = parser.add_argument_group("noise and starts")
    noise.add_argument("--noise-theta", type=float, default=0.15, help="OU mean reversion [1/s]")
    noise.add_argument(
        "--noise-sigma",
        type=float,
        default=0.15,
        help="OU noise scale [action units / sqrt(s)]; 0 = pure expert (0.3 leaves the lane in most episodes)",
    )
    noise.add_argument(
        "--initial-offset", type=float, default=0.5, help="max |lateral| spawn offset [m] (clipped to the lane)"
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
    from caril_policy.sim.driving_env import IMAGE_SIDES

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
    from highway_env.vehicle.kinematics import Vehicle

    from caril_policy.sim import CAMERAS, MAX_STEERING_ANGLE, PALETTES, ROUTE_NAMES, TOWNS

    towns = _parse_list(args.towns, list(TOWNS), "towns")
    routes = _parse_list(args.routes, list(ROUTE_NAMES), "routes")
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
        "episodes_per_route": args.episodes,
        "max_steps": args.max_steps,
        "image_size": list(image_size),
        "camera": args.camera,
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


def plan_identity(config: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in config.items() if k not in NON_PLAN_KEYS}


def check_output(args: argparse.Namespace, config: dict[str, Any]) -> Staging:
    """Errors for the output / staging state; returns the staging directory."""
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
        plan = staging.read_plan()
        differences = _differences(plan.get("config", {}), plan_identity(config))
        if differences:
            raise UsageError(
                f"--resume: the interrupted run at {staging.root} used other settings ("
                + "; ".join(differences)
                + "); repeat its settings, or pass --overwrite to start over"
            )
        if output_used and not _is_complete_collection(output):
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


def _is_complete_collection(output: Path) -> bool:
    """A finished ``caril-collect`` output (its staging may survive a kill right after the rename)."""
    return dataset_problem(output) is None and (output / "meta" / "caril.json").is_file()


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{key}.")
        elif _normalise(a) != _normalise(b):
            out.append(f"{prefix}{key}: was {a!r}, now {b!r}")
    return out


def _normalise(value):
    if isinstance(value, tuple):
        return list(value)
    return value


# ----------------------------------------------------------------------------------------------
# episodes


def episode_seed(base_seed: int, town: str, route: str, repeat: int, stream: str = "record") -> int:
    """A 32-bit seed for one episode, from the base seed and the episode's NAME (not its order)."""
    words = [base_seed, zlib.crc32(town.encode()), zlib.crc32(route.encode()), repeat, zlib.crc32(stream.encode())]
    return int(np.random.SeedSequence(words).generate_state(1, dtype=np.uint32)[0])


def plan_episodes(config: dict[str, Any]) -> list[dict[str, Any]]:
    episodes = []
    for town in config["towns"]:
        for route in config["routes"]:
            for repeat in range(config["episodes_per_route"]):
                episodes.append(
                    {
                        "plan_index": len(episodes),
                        "town": town,
                        "route": route,
                        "repeat": repeat,
                        "seed": episode_seed(config["seed"], town, route, repeat),
                    }
                )
    return episodes


def make_env(config: dict[str, Any], town: str, route: str, steering_range_rad: float, image_size=None):
    from caril_policy.sim import CarilDrivingEnv

    return CarilDrivingEnv(
        town=town,
        route=route,
        image_size=tuple(image_size or config["image_size"]),
        camera=config["camera"],
        palette=config["palette"],
        speed=config["speed"],
        policy_frequency=config["fps"],
        steering_range=steering_range_rad,
        lane_margin=config["lane_margin"],
        max_steps=config["max_steps"],
        initial_offset=config["initial_offset_m"],
        initial_heading=math.radians(config["initial_heading_deg"]),
        disturbance_sigma=0.0,
    )


def drive(env, seed: int, config: dict[str, Any], on_frame=None) -> dict[str, Any]:
    """One DART episode: execute clip(expert + OU noise); call ``on_frame(obs, info, executed)``."""
    from caril_policy.sim import OrnsteinUhlenbeckNoise

    noise_cfg = config["noise"]
    noise = OrnsteinUhlenbeckNoise(
        noise_cfg["theta"], noise_cfg["sigma"], 1.0 / config["fps"], np.random.default_rng([seed, NOISE_STREAM])
    )
    obs, info = env.reset(seed=seed)
    steps = 0
    expert = []
    while True:
        label = float(info["expert_action"])
        executed = min(max(label + noise.sample(), -1.0), 1.0)
        expert.append(info["expert_steering"])
        if on_frame is not None:
            on_frame(obs, info, executed)
        obs, _, terminated, truncated, info = env.step(np.array([executed], dtype=np.float32))
        steps += 1
        if terminated or truncated:
            return {
                "frames": steps,
                "goal_reached": bool(info["goal_reached"]),
                "off_road": bool(info["off_road"]),
                "truncated": bool(truncated),
                "final_progress_fraction": float(info["progress_fraction"]),
                "expert_steering": np.asarray(expert, dtype=np.float64),
            }


# ----------------------------------------------------------------------------------------------
# steering range


def choose_steering_range(config: dict[str, Any], log=print) -> tuple[float, dict[str, Any]]:
    """Steering range [rad] of the plan and the record of how it was chosen."""
    if config["steering_range"] != "auto":
        rad = math.radians(float(config["steering_range"]))
        return rad, {"mode": "given", "steering_range_deg": float(config["steering_range"])}
    step = config["range_step_deg"]
    cap = math.floor(config["range_cap_deg"] / step + 1e-9) * step
    limit = config["range_max_saturated"]
    candidates = [step * k for k in range(1, round(cap / step) + 1)]
    pilots = []

    def pilot(range_deg: float) -> np.ndarray:
        started = time.perf_counter()
        angles = []
        for town in config["towns"]:
            for route in config["routes"]:
                env = make_env(config, town, route, math.radians(range_deg), config["pilot_image_size"])
                for repeat in range(config["pilot_episodes_per_route"]):
                    seed = episode_seed(config["seed"], town, route, repeat, stream="pilot")
                    angles.append(np.degrees(np.abs(drive(env, seed, config)["expert_steering"])))
                env.close()
        angles = np.concatenate(angles)
        share = float((angles > range_deg + 1e-9).mean())
        pilots.append(
            {
                "steering_range_deg": range_deg,
                "frames": len(angles),
                "saturated_share": share,
                "abs_expert_deg_q50": float(np.quantile(angles, 0.5)),
                "abs_expert_deg_q99": float(np.quantile(angles, 0.99)),
                "abs_expert_deg_max": float(angles.max()),
                "seconds": round(time.perf_counter() - started, 2),
            }
        )
        log(
            f"pilot at {range_deg:g} deg: {len(angles)} frames, {share:.2%} of expert angles beyond it "
            f"(limit {limit:.1%}), 99% of |expert| <= {pilots[-1]['abs_expert_deg_q99']:.1f} deg"
        )
        return angles

    # Scan upwards: the first candidate whose OWN pilot keeps the share within the limit. The noise
    # is in action units, so it grows in radians with the range and the states visited (and the
    # corrections they need) change with it: each candidate has to be piloted at its own range.
    chosen = cap
    for candidate in candidates:
        angles = pilot(candidate)
        if (angles > candidate + 1e-9).mean() <= limit:
            chosen = candidate
            break
    return math.radians(chosen), {
        "mode": "auto",
        "steering_range_deg": chosen,
        "rule": (
            f"smallest multiple of {step:g} deg (at most the expert's max steering angle, {cap:g} deg) "
            f"whose own pilot run has <= {limit:.1%} of expert steering angles beyond it"
        ),
        "max_saturated": limit,
        "cap_deg": cap,
        "pilot_episodes_per_route": config["pilot_episodes_per_route"],
        "pilot_image_size": config["pilot_image_size"],
        "pilots": pilots,
    }


# ----------------------------------------------------------------------------------------------
# workers

_WORKER: dict[str, Any] = {}


def _init_worker(plan: dict[str, Any], staging_root: str, in_pool: bool) -> None:
    if in_pool:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C
        _die_with_parent()
    _WORKER.clear()
    _WORKER.update(plan=plan, staging=Staging(Path(staging_root)), envs={})


def _die_with_parent() -> None:
    """Linux: get SIGKILL when the parent dies, so a killed run leaves no orphaned recorders."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        if os.getppid() == 1:
            os._exit(1)
    except (OSError, AttributeError):
        pass


def _record_task(episode: dict[str, Any]) -> dict[str, Any]:
    with lerobot_speedups(), quiet_datasets():
        return record_episode(episode, _WORKER["plan"], _WORKER["staging"], _WORKER["envs"])


def record_episode(
    episode: dict[str, Any], plan: dict[str, Any], staging: Staging, envs: dict | None = None
) -> dict[str, Any]:
    """Record one planned episode into its own LeRobotDataset and publish it as a finished shard."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    config = plan["config"]
    started = time.perf_counter()
    key = (episode["town"], episode["route"])
    envs = {} if envs is None else envs
    if key not in envs:
        envs[key] = make_env(config, *key, plan["steering_range_rad"])
    env = envs[key]
    tmp_root = staging.tmp_path(episode["plan_index"])
    if tmp_root.exists():
        shutil.rmtree(tmp_root)
    dataset = LeRobotDataset.create(
        f"{plan['repo_id']}-episode-{episode['plan_index']:06d}",
        fps=config["fps"],
        features=plan["features"],
        root=tmp_root,
        use_videos=False,
        image_writer_threads=config["image_writer_threads"],
    )
    cache_task_index(dataset.meta)
    task = build_task(*key)
    camera, image = config["camera"], image_key(config["camera"])

    def on_frame(obs, info, executed):
        position = info["position"]
        dataset.add_frame(
            {
                image: obs["pixels"][camera],
                ACTION_KEY: np.array([info["expert_action"]], dtype=np.float32),
                EXECUTED_ACTION_KEY: np.array([executed], dtype=np.float32),
                POSE_KEY: np.array([position[0], position[1], info["heading"]], dtype=np.float32),
                LANE_KEY: np.array([info["lateral_offset"], info["heading_error"]], dtype=np.float32),
                PROGRESS_KEY: np.array([info["progress"], info["progress_fraction"]], dtype=np.float32),
                EXPERT_STEERING_KEY: np.array([info["expert_steering"]], dtype=np.float32),
                "task": task,
            }
        )

    try:
        outcome = drive(env, episode["seed"], config, on_frame)
        dataset.save_episode()
    finally:
        dataset.finalize()
    outcome.pop("expert_steering")
    info = {**episode, **outcome, "seconds": round(time.perf_counter() - started, 3)}
    staging.publish(tmp_root, episode["plan_index"], info)
    return info


# ----------------------------------------------------------------------------------------------
# the run


def _interrupt_hook() -> tuple[int, int] | None:
    """Test hook ``CARIL_COLLECT_TEST_INTERRUPT=KILL:<n>|INT:<n>``: after n finished episodes of this
    run the main process sends itself SIGKILL (a hard kill: no cleanup, no finalize) or SIGINT (a
    Ctrl-C), at a deterministic point, to test crash safety and --resume."""
    value = os.environ.get(TEST_INTERRUPT_ENV)
    if not value:
        return None
    kind, _, count = value.partition(":")
    signum = {"KILL": signal.SIGKILL, "INT": signal.SIGINT}[kind.upper()]
    return signum, int(count)


def record_pending(plan: dict[str, Any], staging: Staging, workers: int, log=print) -> dict[str, Any]:
    """Record every planned episode that has no finished shard yet."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    import tqdm as tqdm_module
    from tqdm import tqdm

    # No tqdm monitor thread: it would make every later fork() (a second collection in the same
    # process, e.g. in tests) fork a multi-threaded process.
    tqdm_module.tqdm.monitor_interval = 0

    done = staging.finished()
    pending = [e for e in plan["episodes"] if e["plan_index"] not in done]
    total = len(plan["episodes"])
    if done:
        log(f"resuming: {len(done)} of {total} episodes already recorded, {len(pending)} to go")
    hook = _interrupt_hook()
    started = time.perf_counter()
    frames = 0
    recorded = 0

    def finished(info):
        nonlocal frames, recorded
        frames += info["frames"]
        recorded += 1
        progress.update(1)
        rate = frames / max(time.perf_counter() - started, 1e-9)
        progress.set_postfix(frames=frames, fps=f"{rate:.0f}")
        if hook and recorded == hook[1]:
            os.kill(os.getpid(), hook[0])

    workers = max(1, min(workers, len(pending)))
    executor = None
    if workers > 1:
        # fork: the workers inherit the imported modules (a fresh interpreter needs ~8 s to import
        # lerobot). Python 3.12 warns on any fork of a process with native threads (numpy's BLAS,
        # pyarrow's pools, ...); those libraries reinitialise after fork, and the workers use no
        # torch ops. A process pool executor (unlike multiprocessing.Pool) reports a worker that
        # died (e.g. killed for memory) as an error instead of waiting for it forever.
        with warnings.catch_warnings():
            warnings.filterwarnings(
                "ignore", message=r".*use of fork\(\) may lead to deadlocks", category=DeprecationWarning
            )
            executor = ProcessPoolExecutor(
                workers,
                mp_context=multiprocessing.get_context("fork"),
                initializer=_init_worker,
                initargs=(plan, str(staging.root), True),
            )
            futures = [executor.submit(_record_task, episode) for episode in pending]
    progress = tqdm(total=total, initial=len(done), desc="recording", unit="ep", dynamic_ncols=True)
    try:
        if executor is None:
            _init_worker(plan, str(staging.root), in_pool=False)
            for episode in pending:
                finished(_record_task(episode))
        else:
            for future in as_completed(futures):
                finished(future.result())
    except BaseException:
        if executor is not None:
            # Ctrl-C or an error: queued episodes are cancelled, the ones in progress are finished
            # and kept (the workers ignore SIGINT); a second Ctrl-C stops them at once.
            try:
                executor.shutdown(wait=True, cancel_futures=True)
            except BaseException:
                for process in list(getattr(executor, "_processes", {}).values()):
                    process.kill()
                raise
        raise
    finally:
        progress.close()
    if executor is not None:
        executor.shutdown(wait=True)
    return {"frames": frames, "episodes": recorded, "seconds": time.perf_counter() - started}


def aggregate(plan: dict[str, Any], staging: Staging, output: Path, recording: dict[str, Any], log=print) -> dict:
    """Merge the finished shards (plan order) with LeRobot, add meta/caril.json, move it to ``output``."""
    from lerobot.datasets.aggregate import aggregate_datasets

    done = staging.finished()
    missing = [e["plan_index"] for e in plan["episodes"] if e["plan_index"] not in done]
    if missing:
        raise RuntimeError(f"cannot aggregate: {len(missing)} episode(s) unrecorded, e.g. {missing[0]}")
    indices = [e["plan_index"] for e in plan["episodes"]]
    shutil.rmtree(staging.aggregate, ignore_errors=True)
    started = time.perf_counter()
    log(f"aggregating {len(indices)} episode shards with LeRobot's aggregate_datasets ...")
    with lerobot_speedups(), hf_datasets_cache(staging.hf_cache):
        aggregate_datasets(
            repo_ids=[f"{plan['repo_id']}-episode-{i:06d}" for i in indices],
            aggr_repo_id=plan["repo_id"],
            roots=[staging.shard_path(i) for i in indices],
            aggr_root=staging.aggregate,
            # One parquet file per shard: appending instead re-reads and rewrites the growing
            # destination file for every shard (quadratic in the number of episodes).
            concatenate_data=False,
        )
    aggregation_seconds = time.perf_counter() - started

    config = plan["config"]
    columns = read_columns(staging.aggregate, [ACTION_KEY, EXPERT_STEERING_KEY, EXECUTED_ACTION_KEY])
    action = columns[ACTION_KEY].astype(np.float32).reshape(-1)
    if config["steering_scale"] == "auto":
        scale = choose_steering_scale(torch.from_numpy(action), max_saturated=config["scale_max_saturated"])
        scale_choice = {
            "mode": "auto",
            "rule": "caril_policy.steering.choose_steering_scale: the largest candidate scale that clips "
            f"at most {config['scale_max_saturated']:.1%} of the recorded labels",
            "max_saturated": config["scale_max_saturated"],
        }
    else:
        scale = float(config["steering_scale"])
        scale_choice = {"mode": "given"}

    scale_choice["candidates"] = list(SCALE_CANDIDATES)
    summary = label_summary(action, scale, config["num_bins"])
    expert_deg = np.degrees(np.abs(columns[EXPERT_STEERING_KEY].astype(np.float64).reshape(-1)))
    range_deg = float(plan["steering_range_deg"])
    episodes_table = [
        {
            k: done[i][k]
            for k in (
                "plan_index",
                "town",
                "route",
                "repeat",
                "seed",
                "frames",
                "goal_reached",
                "off_road",
                "truncated",
                "final_progress_fraction",
            )
        }
        | {"episode_index": n}
        for n, i in enumerate(indices)
    ]
    caril = {
        "format": CARIL_META_FORMAT,
        "kind": "raw",
        "steering_scale": float(scale),
        "steering_range_rad": float(plan["steering_range_rad"]),
        "steering_range_deg": float(range_deg),
        "num_bins": config["num_bins"],
        "frames": len(action),
        "episodes": len(indices),
        "towns": config["towns"],
        "routes": config["routes"],
        "camera": config["camera"],
        "image_size": config["image_size"],
        "fps": config["fps"],
        "class_histogram": summary["class_histogram"],
        "bin_edges": summary["bin_edges"],
        "saturated_share": {
            **summary["saturated_share"],
            "labels_at_range": float((np.abs(action) >= 1.0).mean()),
            "expert_beyond_range": float((expert_deg > range_deg + 1e-6).mean()),
        },
        "label_quantiles": summary["label_quantiles"],
        "expert_steering_abs_deg_quantiles": {
            f"q{round(q * 100):02d}": float(np.quantile(expert_deg, q)) for q in (0.5, 0.9, 0.99)
        }
        | {"max": float(expert_deg.max())},
        "executed_minus_label_std": float(np.std(columns[EXECUTED_ACTION_KEY].astype(np.float64).reshape(-1) - action)),
        "steering_range_choice": plan["steering_range_choice"],
        "steering_scale_choice": scale_choice,
        "outcomes": {
            "goal_reached": sum(e["goal_reached"] for e in episodes_table),
            "off_road": sum(e["off_road"] for e in episodes_table),
            "truncated": sum(e["truncated"] for e in episodes_table),
        },
        "collection": {**plan["config"], "command": plan.get("command")},
        "columns": {k: v for k, v in COLUMN_DOCS.items() if k in plan["features"]},
        "episodes_table": episodes_table,
        "timing": {
            "recording_seconds_last_run": round(recording["seconds"], 2),
            "aggregation_seconds": round(aggregation_seconds, 2),
        },
    }
    write_caril_metadata(staging.aggregate, caril)
    problem = dataset_problem(staging.aggregate)
    if problem:
        raise RuntimeError(f"aggregated dataset is not complete: {problem}")
    if output.exists():
        remove_dataset_dir(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    os.rename(staging.aggregate, output)
    staging.remove()
    return caril | {"aggregation_seconds": aggregation_seconds}


def new_plan(config: dict[str, Any], staging: Staging, argv: list[str], log=print) -> dict[str, Any]:
    steering_range_rad, range_choice = choose_steering_range(config, log)
    plan = {
        "repo_id": config["repo_id"],
        "config": plan_identity(config),
        "command": "caril-collect " + shlex.join(argv),
        "steering_range_rad": steering_range_rad,
        "steering_range_deg": float(range_choice["steering_range_deg"]),
        "steering_range_choice": range_choice,
        "features": {
            k: {**v, "shape": list(v["shape"])}
            for k, v in raw_features(tuple(config["image_size"]), config["camera"]).items()
        },
        "episodes": plan_episodes(config),
    }
    staging.create(plan)
    return staging.read_plan()


def _features_from_plan(plan: dict[str, Any]) -> dict[str, Any]:
    return {k: {**v, "shape": tuple(v["shape"])} for k, v in plan["features"].items()}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        config = resolve_config(args)
        staging = check_output(args, config)
    except UsageError as error:
        parser.error(str(error))
    output: Path = args.output

    if args.overwrite:
        if output.exists() and any(output.iterdir()):
            remove_dataset_dir(output)
        if staging.root.exists():
            staging.remove()
    if args.resume and _is_complete_collection(output):
        staging.remove()
        print(f"{output} is already complete; removed the leftover staging directory {staging.root}")
        return 0
    if args.resume:
        staging.clean_for_resume()
        plan = staging.read_plan()
    else:
        plan = new_plan(config, staging, argv)
    plan["features"] = _features_from_plan(plan)
    plan["config"] = {
        **plan["config"],
        "workers": config["workers"],
        "image_writer_threads": config["image_writer_threads"],
    }
    print(
        f"collecting {len(plan['episodes'])} episodes ({', '.join(config['towns'])} x {', '.join(config['routes'])} "
        f"x {config['episodes_per_route']}) at {config['image_size'][0]}x{config['image_size'][1]}, steering range "
        f"{plan['steering_range_deg']:g} deg, {config['workers']} worker(s); staging in {staging.root}"
    )
    try:
        recording = record_pending(plan, staging, config["workers"])
    except KeyboardInterrupt:
        done = len(staging.finished())
        print(
            f"\ninterrupted: {done} of {len(plan['episodes'])} episodes are recorded in {staging.root}; "
            f"rerun the same command with --resume to finish",
            file=sys.stderr,
        )
        return 130
    except Exception:
        done = len(staging.finished())
        print(
            f"\nrecording failed; the {done} finished episodes stay in {staging.root} "
            "(rerun the same command with --resume once the cause is fixed)",
            file=sys.stderr,
        )
        raise
    caril = aggregate(plan, staging, output, recording)
    print(
        f"wrote {caril['frames']} frames in {caril['episodes']} episodes to {output} "
        f"(repo id {plan['repo_id']}); steering range {caril['steering_range_deg']:g} deg, "
        f"label scale {caril['steering_scale']:g} (clips {caril['saturated_share']['chosen_scale']:.1%} of labels; "
        f"the paper's x4 would clip {caril['saturated_share']['paper_scale_4']:.1%}); "
        f"class histogram {caril['class_histogram']}; aggregation {caril['aggregation_seconds']:.1f} s; "
        f"metadata in {output / 'meta' / 'caril.json'}"
    )
    return 0


def load_collected(root: Path, repo_id: str | None = None):
    """The dataset at ``root`` and its CARIL metadata (convenience for notebooks and tests)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(repo_id or f"local/{Path(root).name}", root=root), read_caril_metadata(root)


if __name__ == "__main__":
    sys.exit(main())
