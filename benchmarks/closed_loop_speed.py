"""Closed-loop speed: env steps per second with the policy driving, against the env alone (the limit),
and the route metrics' time per trial against the time the trial took to drive.

For each (backbone, image size) it drives town_b's straight route: the env alone with a constant
action, then caril-eval's rollout of the ``caril`` arm (LeRobot preprocessing, select_action with the
correction, the per-step log) with one env and with batches of 10 and 30 seeded envs (30: the demo's
scenarios per condition, the evaluator's own batch), then computes one trial's metrics.
Run: .venv/bin/python benchmarks/closed_loop_speed.py [--threads 1] [--cases pilotnet:64]
(``--threads 1``: one torch thread, as caril-eval's workers run; the default is torch's own).
"""

import argparse
import os
import platform
import time

import numpy as np
import torch
from untrained_policy import untrained_policy

from caril_policy.evaluation.closed_loop.arms import ARMS, ArmContext, LoadedPolicy
from caril_policy.evaluation.closed_loop.experiment import stream_seed, trial_metrics
from caril_policy.evaluation.closed_loop.rollout import run_trials
from caril_policy.sim import CarilDrivingEnv, World, paper_scenarios

CASES = (("pilotnet", 64), ("resnet18", 64), ("resnet18", 160))
N_POINTS = 200


def env_alone(world: World, steps: int) -> float:
    env, done, count, start = (
        CarilDrivingEnv(town="town_b", route="straight", world=world),
        True,
        0,
        time.perf_counter(),
    )
    while count < steps:
        if done:
            env.reset(seed=count)
        _, _, terminated, truncated, _ = env.step(np.zeros(1, dtype=np.float32))
        done, count = terminated or truncated, count + 1
    return count / (time.perf_counter() - start)


def closed_loop(loaded: LoadedPolicy, world: World, trials: int) -> tuple[float, list, float]:
    scenarios = paper_scenarios("town_b", trials, routes=("straight",))
    start = time.perf_counter()
    arm = ARMS["caril"].build(ArmContext(loaded))
    done = run_trials(arm, scenarios, world, [stream_seed(s, "caril", 0) for s in scenarios])
    seconds = time.perf_counter() - start
    return sum(len(t.steps) for t in done) / seconds, done, seconds / trials


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    parser.add_argument("--cases", default=",".join(f"{b}:{s}" for b, s in CASES), help="backbone:size,...")
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    cases = [(case.split(":")[0], int(case.split(":")[1])) for case in args.cases.split(",")]
    print(f"load average {os.getloadavg()[0]:.1f} at the start")
    print(f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads")
    print(f"{'backbone':9} {'size':>4} {'env alone':>10} {'B=1 steps/s':>12} {'ratio':>6} {'B=10 steps/s':>13}"
          f" {'ratio':>6} {'B=30 steps/s':>13} {'ratio':>6} {'metrics s/trial':>16} {'of drive time':>14}")  # fmt: skip
    for backbone, size in cases:
        policy, pre, post = untrained_policy(backbone, size)
        with torch.no_grad():  # steer exactly 0 and be sure of it: whole episodes on the straight route
            policy.model.regression_head[-1].weight.zero_()
            policy.model.regression_head[-1].bias.zero_()
            policy.model.classification_head[-1].bias[5] = 30.0

        world = World(image_size=(size, size), initial_offset=0.0)
        loaded = LoadedPolicy("untrained", policy, pre, post)
        alone = env_alone(world, 600)
        single, (trial,), single_trial_seconds = closed_loop(loaded, world, 1)
        batched, _, _ = closed_loop(loaded, world, 10)
        evaluator, _, _ = closed_loop(loaded, world, 30)
        start = time.perf_counter()
        trial_metrics(trial, N_POINTS, world.policy_frequency)
        metrics = time.perf_counter() - start
        print(
            f"{backbone:9} {size:4d} {alone:10.0f} {single:12.0f} {single / alone:6.2f} {batched:13.0f}"
            f" {batched / alone:6.2f} {evaluator:13.0f} {evaluator / alone:6.2f} {metrics:16.3f}"
            f" {metrics / single_trial_seconds:14.2f}"
        )
    print(f"limit: the env alone (ratio 1.0); metrics at {N_POINTS} points against the trial's own drive time")


if __name__ == "__main__":
    main()
