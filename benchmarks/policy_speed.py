"""Policy inference cost at batch 1 on CPU, as ratios against the bare network forward (the limit).

For each backbone at the quickstart (64x64) and paper (160x160) image sizes it times:
  forward       encoder + heads alone (CarilNet.forward)
  select_action preprocessor -> select_action (forward, softmax, correction, units) -> postprocessor
  correction    correct_steering alone
Targets: correction < 2% of the forward and select_action < 1.2x the forward (resnet18, resnet50).
Run: .venv/bin/python benchmarks/policy_speed.py
"""

import platform
import statistics
import time

import torch
from untrained_policy import IMAGE, untrained_policy

from caril_policy import correct_steering

SIZES = {"quickstart": 64, "paper": 160}
BACKBONES = ("pilotnet", "resnet18", "resnet50")
TARGETED = ("resnet18", "resnet50")
CORRECTION_LIMIT, SELECT_LIMIT = 0.02, 1.2


def interleaved_medians(fns: list, repeats: int, warmup: int = 5) -> list[float]:
    """Median seconds per call of each function, timed in turn so all see the same machine load."""
    times: list[list[float]] = [[] for _ in fns]
    for repeat in range(warmup + repeats):
        for fn, samples in zip(fns, times, strict=True):
            start = time.perf_counter()
            fn()
            if repeat >= warmup:
                samples.append(time.perf_counter() - start)
    return [statistics.median(samples) for samples in times]


def measure(backbone: str, size: int) -> tuple[float, float, float]:
    policy, preprocessor, postprocessor = untrained_policy(backbone, size, steering_scale=4.0)
    observation = {IMAGE: torch.rand(1, 3, size, size)}
    images = preprocessor(observation)[IMAGE]
    with torch.inference_mode():
        policy.select_action(preprocessor(observation))
        step = policy.last_step

        def corrections():  # 50 calls: one is too short to time alone
            for _ in range(50):
                correct_steering(step.regression, step.probs, policy.bin_edges, generator=policy._generator)

        forward, select, correction = interleaved_medians(
            [
                lambda: policy.model(images),
                lambda: postprocessor(policy.select_action(preprocessor(observation))),
                corrections,
            ],
            repeats=20 if backbone == "resnet50" else 60,
        )
    correction /= 50
    return forward, select, correction


def main() -> None:
    print(f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads")
    print(f"{'backbone':10} {'size':>10} {'forward ms':>11} {'select/fwd':>11} {'corr/fwd':>9} {'corr us':>8}  target")
    for backbone in BACKBONES:
        for name, size in SIZES.items():
            forward, select, correction = measure(backbone, size)
            select_ratio, correction_ratio = select / forward, correction / forward
            verdict = "-"
            if backbone in TARGETED:
                ok = correction_ratio < CORRECTION_LIMIT and select_ratio < SELECT_LIMIT
                verdict = "met" if ok else "MISSED"
            print(
                f"{backbone:10} {name + ' ' + str(size):>10} {forward * 1e3:11.2f} {select_ratio:11.3f}"
                f" {correction_ratio:9.4f} {correction * 1e6:8.0f}  {verdict}"
            )
    print(f"limits: select_action/forward < {SELECT_LIMIT}, correction/forward < {CORRECTION_LIMIT} ({TARGETED})")


if __name__ == "__main__":
    main()
