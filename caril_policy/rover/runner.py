"""What ``caril-rover-sim`` runs once its arguments are parsed (:mod:`caril_policy.rover.cli`): the world and
roads checked from the flags, the SDK server until Ctrl-C, and the score of a run's log."""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import math
import signal
import sys
from pathlib import Path

from caril_policy.cli_support import UsageError
from caril_policy.rover.rover_world import Roads, RoverWorld
from caril_policy.rover.score import read_log, report, score_episodes, summarize
from caril_policy.rover.server import RoverServer
from caril_policy.sim.roads import ROUTE_NAMES, TOWNS
from caril_policy.sim.scenarios import DISTRIBUTIONS
from caril_policy.sim.world import World


def _names(text: str, valid, what: str) -> tuple[str, ...]:
    items = tuple(s.strip() for s in text.split(",") if s.strip())
    unknown = [s for s in items if s not in valid]
    if not items or unknown or len(set(items)) != len(items):
        raise UsageError(f"--{what} must name distinct {what} from {', '.join(valid)}; got {text!r}")
    return items


def _image_size(text: str) -> tuple[int, int]:
    try:
        sides = [int(v) for v in text.lower().split("x")]
    except ValueError:
        raise UsageError(f"--image-size must be N or HxW, got {text!r}") from None
    if len(sides) not in (1, 2):
        raise UsageError(f"--image-size must be N or HxW, got {text!r}")
    return (sides[0], sides[-1])


def resolve(args: argparse.Namespace):
    """``(World, Roads)`` from the flags; a bad value is a :class:`UsageError` naming its flag."""
    if not 0 < args.port < 65536:
        raise UsageError(f"--port must be in 1..65535, got {args.port}")
    if args.log.exists() and not args.overwrite:
        raise UsageError(f"--log {args.log} exists: score it, move it, or pass --overwrite")
    if args.scenarios is not None and args.scenarios not in DISTRIBUTIONS:
        raise UsageError(f"unknown --scenarios {args.scenarios!r}; valid: {', '.join(DISTRIBUTIONS)}")
    if args.seed < 0:
        raise UsageError(f"--seed must be non-negative, got {args.seed}")
    if not (math.isfinite(args.expert_lateral_accel) and args.expert_lateral_accel >= 0):
        raise UsageError(f"--expert-lateral-accel must be a non-negative number, got {args.expert_lateral_accel}")
    roads = Roads(
        scenarios=args.scenarios,
        towns=_names(args.towns, tuple(TOWNS), "towns"),
        routes=_names(args.routes, ROUTE_NAMES, "routes"),
        seed=args.seed,
        stream=args.stream,
    )
    settings = {
        "image_size": _image_size(args.image_size),
        "camera": args.camera,
        "palette": args.palette,
        "speed": args.speed,
        "policy_frequency": args.fps,
        "steering_range": math.radians(args.steering_range),
        "lane_margin": args.lane_margin,
        "initial_offset": args.initial_offset,
        "initial_heading": math.radians(args.initial_heading),
        "disturbance_sigma": args.disturbance_sigma,
        "disturbance_theta": args.disturbance_theta,
        "max_steps": args.max_steps,
    }
    flags = {"policy_frequency": "fps", "initial_heading": "initial-heading", "steering_range": "steering-range"}
    try:
        world = World(**settings)
    except ValueError as error:
        names = [name for name in settings if name in str(error)] or ["world"]
        raise UsageError(f"--{flags.get(names[0], names[0].replace('_', '-'))}: {error}") from None
    return world, roads


def serve(args: argparse.Namespace, world: World, roads: Roads) -> int:
    """The SDK server on ``args.host:args.port`` until Ctrl-C or SIGTERM, logging every step to ``args.log``."""
    try:  # bind before the log is opened: a port in use must not truncate a log another server is writing
        server = RoverServer(None, args.host, args.port)
    except OSError as error:
        if error.errno != errno.EADDRINUSE:
            raise
        print(
            f"caril-rover-sim: port {args.port} on {args.host} is in use (another SDK server?): stop what "
            "listens there, or choose --port (LeRobot's unmodified earthrover robot needs 8000)",
            file=sys.stderr,
        )
        return 1
    args.log.parent.mkdir(parents=True, exist_ok=True)
    with server, args.log.open("w") as log:
        server.world = rover = RoverWorld(world, roads, log, args.expert_lateral_accel)
        signal.signal(signal.SIGTERM, _interrupt)
        height, width = world.image_size
        where = roads.scenarios or f"towns {','.join(roads.towns)} x routes {','.join(roads.routes)}"
        print(
            f"caril-rover-sim: EarthRover SDK on http://{args.host}:{args.port} ({where}, stream {roads.stream}, "
            f"seed {roads.seed}; {world.policy_frequency} steps/s of simulated time, one per POST /control; "
            f"{height}x{width} {world.camera} camera); log {args.log}; Ctrl-C stops",
            flush=True,
        )
        with contextlib.suppress(KeyboardInterrupt):
            server.serve_forever()
    print(f"caril-rover-sim: stopped after {rover.steps} steps; score with: caril-rover-sim score {args.log}")
    return 0


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def score(log: Path, as_json: bool) -> int:
    summary = summarize(score_episodes(read_log(log)))
    print(json.dumps(summary, indent=2) if as_json else report(summary, log))
    return 0
