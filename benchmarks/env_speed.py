"""Steps per second of ``caril/Driving-v0`` on one core, as ratios against the targets below.

Each case runs ``env.step`` with a constant action for a fixed wall time, resetting at episode ends
(resets included). "simulation" is ``step`` without the observation (dynamics, route tracking,
expert label, info); its resets still render one frame each. Prints one line per case, writes nothing.

    .venv/bin/python benchmarks/env_speed.py [--seconds 3]
"""

import argparse
import time

import numpy as np

from caril_policy.sim import CarilDrivingEnv

CAMERA_TARGET = 800.0  # env steps/s with a camera observation and the expert label
SIMULATION_TARGET = 5000.0  # steps/s without the observation


def steps_per_second(env: CarilDrivingEnv, step, seconds: float) -> float:
    action = np.array([0.05], np.float32)
    env.reset(seed=0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        result = step(action)
        steps += 1
        if result[-3] or result[-2]:
            env.reset()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="wall time per case")
    parser.add_argument("--town", default="town_a")
    parser.add_argument("--route", default="mixed")
    args = parser.parse_args()
    cases = [(camera, size) for camera in ("front", "bev") for size in (64, 160)]
    for camera, size in cases:
        env = CarilDrivingEnv(town=args.town, route=args.route, camera=camera, image_size=(size, size))
        rate = steps_per_second(env, env.step, args.seconds)
        ratio = rate / CAMERA_TARGET
        print(f"{camera:>5} {size:>3}x{size:<3} {rate:8.0f} steps/s  {ratio:5.2f} x target {CAMERA_TARGET:.0f}")
    env = CarilDrivingEnv(town=args.town, route=args.route, image_size=(64, 64))
    rate = steps_per_second(env, env._simulate, args.seconds)
    print(f"simulation      {rate:8.0f} steps/s  {rate / SIMULATION_TARGET:5.2f} x target {SIMULATION_TARGET:.0f}")


if __name__ == "__main__":
    main()
