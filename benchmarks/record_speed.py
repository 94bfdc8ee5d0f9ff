"""Recording throughput of caril-collect against the bare env loop it records.

Three runs of the same plan (same episodes, seeds, noise, steering range and image size):

* ``bare``: the env's step + render loop driven by the same DART expert, nothing recorded: the limit;
* ``1 worker``: ``caril-collect --workers 1`` end to end (shards, finalize, LeRobot aggregation,
  meta/caril.json), frames written / wall time;
* ``2 workers``: the same with ``--workers 2``.

Prints the frames/s, the split between recording and aggregation, and the ratios against the targets
(one worker >= 0.7x the bare loop; two workers >= 1.6x one worker)::

    .venv/bin/python benchmarks/record_speed.py --image-size 64 --episodes 3
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, load avg {load:.2f} at start"


def bare_loop(config: dict, plan: dict) -> tuple[int, float]:
    from caril_policy.data.collect.dart import drive, episode_route, make_env

    envs = {}
    frames = 0
    started = time.perf_counter()
    for episode in plan["episodes"]:
        key = (episode["town"], episode["route"])
        if key not in envs:
            road = episode_route(config, *key, episode.get("scenario_index"))
            envs[key] = make_env(config, road, plan["steering_range_rad"])
        frames += drive(envs[key], episode["seed"], config)["frames"]
    return frames, time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--image-size", default="64")
    parser.add_argument("--towns", default="town_a,town_b")
    parser.add_argument("--routes", default="mixed,straight,one_turn,two_turn")
    parser.add_argument("--episodes", type=int, default=3, help="per (town, route)")
    parser.add_argument("--steering-range", default="30", help="fixed, so no pilot runs are timed")
    parser.add_argument("--noise-sigma", default="0.3", help="DART noise (smaller: fewer, longer episodes)")
    parser.add_argument("--image-writer-threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=1, help="best of n for each mode")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args()

    from caril_policy.data.collect import cli as collect
    from caril_policy.data.collect.collection_plan import new_plan
    from caril_policy.data.collect.shards import Staging
    from caril_policy.data.metadata import read_caril_metadata

    common = [
        "--towns", args.towns, "--routes", args.routes, "--episodes", str(args.episodes),
        "--image-size", args.image_size, "--steering-range", args.steering_range, "--noise-sigma", args.noise_sigma,
        "--image-writer-threads", str(args.image_writer_threads), "--seed", "0",
    ]  # fmt: skip
    work = Path(tempfile.mkdtemp(prefix="caril-record-speed-"))
    try:
        # the plan (episodes and seeds) of these settings, without recording anything
        parsed = collect.build_parser().parse_args(["--output", str(work / "plan"), *common])
        config = collect.resolve_config(parsed)
        plan = new_plan(config, Staging(work / "plan.collecting"), [], log=lambda *_: None)

        results = {"machine": machine(), "settings": " ".join(common)}
        best = math.inf
        for _ in range(args.repeats):
            frames, seconds = bare_loop(config, plan)
            best = min(best, seconds)
        results["bare"] = {"frames": frames, "seconds": best, "fps": frames / best}

        for workers in (1, 2):
            best, breakdown = math.inf, {}
            for _ in range(args.repeats):
                out = work / f"w{workers}"
                started = time.perf_counter()
                code = collect.main(["--output", str(out), *common, "--workers", str(workers), "--overwrite"])
                seconds = time.perf_counter() - started
                assert code == 0
                caril = read_caril_metadata(out)
                assert caril["frames"] == frames, (caril["frames"], frames)
                if seconds < best:
                    best, breakdown = seconds, caril["timing"]
            results[f"{workers}_worker"] = {
                "frames": frames,
                "seconds": best,
                "fps": frames / best,
                "recording_seconds": breakdown["recording_seconds_last_run"],
                "aggregation_seconds": breakdown["aggregation_seconds"],
                "recording_fps": frames / breakdown["recording_seconds_last_run"],
            }
    finally:
        shutil.rmtree(work, ignore_errors=True)

    one, two, bare = results["1_worker"], results["2_worker"], results["bare"]
    results["ratio_1_worker_vs_bare"] = one["fps"] / bare["fps"]
    results["ratio_2_vs_1_workers"] = two["fps"] / one["fps"]
    episodes = len(plan["episodes"])
    print(f"\nmachine: {results['machine']}")
    print(f"plan: {episodes} episodes, {frames} frames ({results['settings']})\n")
    print("| mode | wall s | frames/s | recording s (frames/s) | aggregation s |")
    print("|---|---|---|---|---|")
    print(f"| bare env loop | {bare['seconds']:.2f} | {bare['fps']:.0f} | - | - |")
    for key, name in (("1_worker", "caril-collect, 1 worker"), ("2_worker", "caril-collect, 2 workers")):
        r = results[key]
        print(
            f"| {name} | {r['seconds']:.2f} | {r['fps']:.0f} | {r['recording_seconds']:.2f} "
            f"({r['recording_fps']:.0f}) | {r['aggregation_seconds']:.2f} |"
        )
    print(
        f"\n1 worker / bare loop: {results['ratio_1_worker_vs_bare']:.2f}x (target >= 0.7x); "
        f"2 workers / 1 worker: {results['ratio_2_vs_1_workers']:.2f}x (target >= 1.6x)"
    )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
