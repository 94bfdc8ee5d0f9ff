"""``caril-rover-sim``: the EarthRover SDK served by the driving world, and the score of a run from its log.

``caril-rover-sim [--port 8000] [world and road flags] [--log LOG]`` serves the SDK on the loopback until
Ctrl-C (or SIGTERM); ``caril-rover-sim score LOG [--json]`` prints the departures and completions of the
run that wrote LOG. LeRobot's unmodified ``earthrover_mini_plus`` robot talks to ``http://localhost:8000``
only (it ignores ``--robot.sdk_url``; CARIL's plugin makes LeRobot's tools honour it), so the default port
is 8000.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from caril_policy.cli_support import HelpFormatter, UsageError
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


def score(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="caril-rover-sim score", description="Departures and completions of a caril-rover-sim run, from its log."
    )
    parser.add_argument("log", type=Path, help="the server's --log")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = parser.parse_args(argv)
    if not args.log.is_file():
        parser.error(f"{args.log} is not a file")
    from caril_policy.rover import runner  # the command's one deferred import (the world, the server)

    return runner.score(args.log, args.json)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["score"]:
        return score(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    from caril_policy.rover import runner  # the command's one deferred import (the world, the server)

    try:
        world, roads = runner.resolve(args)
    except UsageError as error:
        parser.error(str(error))
    return runner.serve(args, world, roads)


if __name__ == "__main__":
    sys.exit(main())
