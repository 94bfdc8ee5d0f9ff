"""MC-dropout cost at batch 1 on CPU, as ratios against one forward of the network (the limit).

For each backbone and image size it times one forward (CarilNet.forward), ``select_action`` through
the processors, caril-eval's MC-dropout with T = 10 passes (the encoder once, the dropout MLPs on the
features repeated T times: ``caril_policy.uncertainty.mc_dropout``) and, for comparison, the naive
batched version (the whole network on the image repeated T times, dropout on).
Target: MC-dropout with T = 10 below 1.5x one forward (dropout sits only after the encoder).
Run: .venv/bin/python benchmarks/mc_dropout_speed.py
"""

import platform

import torch
from policy_speed import interleaved_medians
from untrained_policy import IMAGE, untrained_policy

from caril_policy.uncertainty import mc_dropout

CASES = (("pilotnet", 64), ("resnet18", 64), ("resnet18", 160), ("resnet50", 160))
PASSES, LIMIT = 10, 1.5


def naive(policy, images) -> None:
    """T full forwards in one batch with every dropout layer on."""
    dropouts = [m for m in policy.model.modules() if isinstance(m, torch.nn.Dropout)]
    for m in dropouts:
        m.train()
    policy.model(images.repeat(PASSES, 1, 1, 1))
    for m in dropouts:
        m.eval()


def main() -> None:
    print(f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads")
    print(f"{'backbone':9} {'size':>4} {'forward ms':>11} {'select/fwd':>11} {'mc/fwd':>7} {'naive/fwd':>10}  target")
    generator = [torch.Generator().manual_seed(0)]
    for backbone, size in CASES:
        policy, preprocessor, postprocessor = untrained_policy(backbone, size)
        observation = {IMAGE: torch.rand(1, 3, size, size)}
        images = preprocessor(observation)[IMAGE]
        with torch.inference_mode():
            forward, select, mc, full = interleaved_medians(
                [
                    lambda policy=policy, images=images: policy.model(images),
                    lambda policy=policy, observation=observation, pre=preprocessor, post=postprocessor: post(
                        policy.select_action(pre(observation))
                    ),
                    lambda policy=policy, images=images: mc_dropout(policy.model, images, PASSES, generator),
                    lambda policy=policy, images=images: naive(policy, images),
                ],
                repeats=10 if backbone == "resnet50" else 40,
            )
        verdict = "met" if mc / forward < LIMIT else "MISSED"
        print(
            f"{backbone:9} {size:4d} {forward * 1e3:11.2f} {select / forward:11.2f} {mc / forward:7.2f}"
            f" {full / forward:10.2f}  {verdict}"
        )
    print(f"limit: MC-dropout (T = {PASSES}) / forward < {LIMIT}")


if __name__ == "__main__":
    main()
