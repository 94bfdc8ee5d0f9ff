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


class Clock:
    """Wall and CPU seconds (this process's) since it was made: on a shared machine the CPU seconds measure the
    work, the wall seconds the work and the neighbours."""

    def __init__(self):
        self.wall, self.cpu = time.perf_counter(), time.process_time()

    def rates(self, count: int) -> tuple[float, float]:
        """``count`` per wall second and per CPU second."""
        return count / (time.perf_counter() - self.wall), count / (time.process_time() - self.cpu)


def env_alone(world: World, steps: int) -> tuple[float, float]:
    env, done, count, clock = CarilDrivingEnv(town="town_b", route="straight", world=world), True, 0, Clock()
    while count < steps:
        if done:
            env.reset(seed=count)
        _, _, terminated, truncated, _ = env.step(np.zeros(1, dtype=np.float32))
        done, count = terminated or truncated, count + 1
    return clock.rates(count)


def closed_loop(loaded: LoadedPolicy, world: World, trials: int) -> tuple[tuple[float, float], list, float]:
    scenarios = paper_scenarios("town_b", trials, routes=("straight",))
    clock = Clock()
    arm = ARMS["caril"].build(ArmContext(loaded))
    done = run_trials(arm, scenarios, world, [stream_seed(s, "caril", 0) for s in scenarios])
    seconds = time.perf_counter() - clock.wall
    return clock.rates(sum(len(t.steps) for t in done)), done, seconds / trials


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
    print("steps/s per wall second (per CPU second of this process); ratio: against the env alone, wall (CPU)")
    for backbone, size in cases:
        policy, pre, post = untrained_policy(backbone, size)
        with torch.no_grad():  # steer exactly 0 and be sure of it: whole episodes on the straight route
            policy.model.regression_head[-1].weight.zero_()
            policy.model.regression_head[-1].bias.zero_()
            policy.model.classification_head[-1].bias[5] = 30.0

        world = World(image_size=(size, size), initial_offset=0.0)
        loaded = LoadedPolicy("untrained", policy, pre, post)
        closed_loop(loaded, world, 1)  # warm-up: what a worker does once (imports, the encoder's inference copy)
        alone = env_alone(world, 600)
        single, (trial,), single_trial_seconds = closed_loop(loaded, world, 1)
        batched, _, _ = closed_loop(loaded, world, 10)
        evaluator, _, _ = closed_loop(loaded, world, 30)
        start = time.perf_counter()
        trial_metrics(trial, N_POINTS, world.policy_frequency)
        metrics = time.perf_counter() - start
        print(f"{backbone} {size}x{size}: env alone {alone[0]:.0f} ({alone[1]:.0f})")
        for label, rates in (("1 env", single), ("10 envs", batched), ("30 envs", evaluator)):
            print(
                f"  policy, {label}: {rates[0]:.0f} ({rates[1]:.0f}) steps/s, ratio {rates[0] / alone[0]:.2f}"
                f" ({rates[1] / alone[1]:.2f})"
            )
        print(f"  metrics {metrics:.3f} s/trial, {metrics / single_trial_seconds:.2f} of the trial's drive time")
    print(f"limit: the env alone (ratio 1.0); metrics at {N_POINTS} points against the trial's own drive time")


if __name__ == "__main__":
    main()
