"""``caril-rover-sim``: the EarthRover SDK served by the driving world, and the score of a run from its log.

``caril-rover-sim [--port 8000] [world and road flags] [--log LOG]`` serves the SDK on the loopback until
Ctrl-C (or SIGTERM); ``caril-rover-sim score LOG [--json]`` prints the departures and completions of the
run that wrote LOG. LeRobot's unmodified ``earthrover_mini_plus`` robot talks to ``http://localhost:8000``
only (it ignores ``--robot.sdk_url``; CARIL's plugin makes LeRobot's tools honour it), so the default port
is 8000.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import math
import signal
import sys
from pathlib import Path

from caril_policy.cli_support import HelpFormatter, UsageError, parse_and_validate
from caril_policy.sim.world import World

WORLD = World()
DEFAULT_LOG = Path("outputs/rover_sim/log.jsonl")
STREAMS = ("record", "eval")
ROVER_IMAGE_SIZE = "480x640"  # what the robot resizes every frame to


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="caril-rover-sim",
        description="Serve the FrodoBots EarthRover SDK (the endpoints LeRobot's earthrover_mini_plus robot calls) "
        "from the CARIL driving world: one world step per POST /control. 'caril-rover-sim score LOG' scores a run.",
        formatter_class=HelpFormatter,
    )
    server = parser.add_argument_group("server")
    server.add_argument("--host", default="127.0.0.1", help="address to listen on (the loopback)")
    server.add_argument("--port", type=int, default=8000, help="port (LeRobot's unmodified robot uses 8000)")
    server.add_argument("--log", type=Path, default=DEFAULT_LOG, help="JSON-lines log of every step, for scoring")
    server.add_argument("--overwrite", action="store_true", help="replace an existing --log")
    roads = parser.add_argument_group("roads (as caril-collect)")
    roads.add_argument("--towns", default="town_a,town_b", help="comma-separated towns, driven route after route")
    roads.add_argument("--routes", default="mixed,straight,one_turn,two_turn", help="comma-separated routes")
    roads.add_argument("--scenarios", default=None, help="random roads of this distribution instead (train, held_out)")
    roads.add_argument("--seed", type=int, default=0, help="base seed of the roads and episodes")
    roads.add_argument(
        "--stream", default="record", choices=STREAMS, help="scenario stream: record (for data), eval (for scoring)"
    )
    world = parser.add_argument_group("world")
    world.add_argument("--image-size", default=ROVER_IMAGE_SIZE, help="camera image HxW (or N): the robot's 480x640")
    world.add_argument("--camera", default=WORLD.camera, help="camera: front or bev")
    world.add_argument("--palette", default=WORLD.palette, help="colour palette")
    world.add_argument("--speed", type=float, default=WORLD.speed, help="car speed at linear command 1 [m/s]")
    world.add_argument("--fps", type=int, default=WORLD.policy_frequency, help="control steps per simulated second")
    world.add_argument(
        "--steering-range", type=float, default=math.degrees(WORLD.steering_range), help="full steering angle [deg]"
    )
    world.add_argument("--lane-margin", type=float, default=WORLD.lane_margin, help="metres beyond the lane edge")
    world.add_argument("--initial-offset", type=float, default=WORLD.initial_offset, help="max spawn offset [m]")
    world.add_argument("--initial-heading", type=float, default=5.0, help="max spawn heading offset [deg]")
    world.add_argument("--disturbance-sigma", type=float, default=WORLD.disturbance_sigma, help="OU steering noise")
    world.add_argument("--disturbance-theta", type=float, default=WORLD.disturbance_theta, help="its mean reversion")
    world.add_argument("--max-steps", type=int, default=None, help="step limit of an episode (default: the route's)")
    expert = parser.add_argument_group("expert (GET /caril/expert, the caril_expert teleoperator)")
    expert.add_argument(
        "--expert-lateral-accel",
        type=float,
        default=2.0,
        help="the expert slows for curves to this lateral acceleration [m/s^2]; 0: always full speed",
    )
    return parser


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
    from caril_policy.rover.rover_world import Roads
    from caril_policy.sim.roads import ROUTE_NAMES, TOWNS
    from caril_policy.sim.scenarios import DISTRIBUTIONS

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


def serve(argv: list[str] | None) -> int:
    args, (world, roads) = parse_and_validate(build_parser(), argv, resolve)
    from caril_policy.rover.rover_world import RoverWorld
    from caril_policy.rover.server import RoverServer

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


def score(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="caril-rover-sim score", description="Departures and completions of a caril-rover-sim run, from its log."
    )
    parser.add_argument("log", type=Path, help="the server's --log")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = parser.parse_args(argv)
    if not args.log.is_file():
        parser.error(f"{args.log} is not a file")
    from caril_policy.rover.score import read_log, report, score_episodes, summarize

    summary = summarize(score_episodes(read_log(args.log)))
    print(json.dumps(summary, indent=2) if args.json else report(summary, args.log))
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["score"]:
        return score(argv[1:])
    return serve(argv)


if __name__ == "__main__":
    sys.exit(main())
