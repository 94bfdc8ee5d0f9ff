"""Did a round's training learn the labels it asked for? The regression's steering error and the classifier's
accuracy on the round's new labelled frames (with their mirrored copies), before the round (the previous
checkpoint) and after it (the round's checkpoint), and the new labels' share of the aggregate: their expected
share of every batch lerobot-train draws uniformly from it. DAgger's labels lie where the policy errs, so
it can beat behaviour cloning only if the rounds' training moves the policy on them; these numbers say
whether it did (docs/data-aggregation.md)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from lerobot.datasets import LeRobotDataset

from caril_policy.evaluation.closed_loop.arms import load_policy
from caril_policy.evaluation.offline.uncertainty_quality import predict_frames

MC_PASSES = 2  # predict_frames' dropout passes (unused here; its minimum)


def head_errors(checkpoint: str, dataset: LeRobotDataset) -> dict:
    """Mean absolute steering error of the regression head (action units, as every steering error of the
    reports; within the label scale, where model units do not clip) and accuracy of the class head."""
    loaded = load_policy(checkpoint)
    frames = predict_frames(loaded, dataset, MC_PASSES)
    error = np.abs(frames["regression"] - frames["target"]).mean() / loaded.policy.config.steering_scale
    return {
        "steering_mae": float(error),
        "class_accuracy": float((frames["logits"].argmax(axis=1) == frames["label"]).mean()),
    }


def label_fit(before: str, after: str, labels: Path, aggregate: Path, copies: int) -> dict | None:
    """The fit of the round's ``labels`` (a LeRobotDataset) by the checkpoints ``before`` and ``after`` its
    training on ``aggregate`` (where they appear ``copies`` times); ``None`` when the round labelled nothing."""
    if not (labels / "meta" / "info.json").is_file():
        return None
    dataset = LeRobotDataset(repo_id=f"local/{labels.name}", root=labels)
    total = json.loads((aggregate / "meta" / "info.json").read_text())["total_frames"]
    return {
        "frames": len(dataset),
        "share_of_batches": len(dataset) * copies / total,
        "before": head_errors(before, dataset),
        "after": head_errors(after, dataset),
    }


def mean_fit(per_run: dict[str, dict | None]) -> dict | None:
    """The runs' mean of each number of :func:`label_fit` (runs that labelled nothing left out)."""
    fits = [fit for fit in per_run.values() if fit is not None]
    if not fits:
        return None

    def mean(values: list[float]) -> float:
        return float(np.mean(values))

    return {
        "runs": len(fits),
        "frames": mean([f["frames"] for f in fits]),
        "share_of_batches": mean([f["share_of_batches"] for f in fits]),
        **{when: {key: mean([f[when][key] for f in fits]) for key in fits[0][when]} for when in ("before", "after")},
    }


def fit_section(results: dict) -> list[str]:
    """The report's section on it, with :func:`fit_table` (nothing for a record written before the label fit)."""
    if "label_fit" not in next(iter(results["strategies"].values()))["rounds"][-1]:
        return []
    return [
        "## Did the rounds learn their labels?",
        "",
        "Both heads on each round's new labelled frames (with their mirrored copies), before the round (the "
        "previous checkpoint) and after its training, and those frames' expected share of the training batches "
        "(uniform sampling over the aggregate); means over runs.",
        "",
        *fit_table(results),
        "",
    ]


def fit_table(results: dict) -> list[str]:
    """Per strategy and round (means over runs): the new labels' share of the batches and both heads on them,
    before and after the round's training."""
    lines = [
        "| strategy | round | new labelled frames | share of the batches | steering error on them (action units), "
        "before -> after "
        "| class accuracy on them, before -> after |",
        "|---|---|---|---|---|---|",
    ]
    for name, entry in results["strategies"].items():
        for r in entry["rounds"][1:]:
            fit = r.get("label_fit")
            if fit is None:
                lines.append(f"| {name} | {r['round']} | 0 | - | - | - |")
                continue
            before, after = fit["before"], fit["after"]
            lines.append(
                f"| {name} | {r['round']} | {fit['frames']:.0f} | {100 * fit['share_of_batches']:.1f}% "
                f"| {before['steering_mae']:.3f} -> {after['steering_mae']:.3f} "
                f"| {100 * before['class_accuracy']:.0f}% -> {100 * after['class_accuracy']:.0f}% |"
            )
    return lines


def fit_sentence(results: dict, strategies: tuple[str, ...] = ("dagger", "bc")) -> str | None:
    """In words, for ``strategies`` (where they ran and their rounds were measured): how far the policy was off
    their new labels before each round and how much of that error the round's training took away."""
    parts = []
    for name in strategies:
        rounds = results["strategies"].get(name, {}).get("rounds", [])[1:]
        fits = [(r["round"], r.get("label_fit")) for r in rounds]
        if not fits or any(fit is None for _, fit in fits):
            return None
        steps = ", ".join(
            f"round {r}: {fit['before']['steering_mae']:.3f} -> {fit['after']['steering_mae']:.3f} "
            f"({100 * fit['share_of_batches']:.1f}% of the batches)"
            for r, fit in fits
        )
        parts.append(f"{name} {steps}")
    return (
        "Mean absolute steering error of the regression head on each round's new labels (action units), before -> "
        f"after the round's training (mean over runs): {'; '.join(parts)}."
    )
