"""Figures of the report: trajectories per route, confidence and case along a trial, the confusion matrix,
and a GIF of the front camera with the live confidence drawn on it (the paper's Fig. 5)."""

from pathlib import Path

import cv2
import numpy as np
from matplotlib.figure import Figure
from PIL import Image
from sklearn.metrics import ConfusionMatrixDisplay

from caril_policy.evaluation.experiment import RouteTrials
from caril_policy.evaluation.rollout import Trial

MODE_STYLE = {
    "without_correction": ("tab:red", "without correction"),
    "with_correction": ("tab:blue", "with correction"),
}
CASE_COLORS = {1: "tab:green", 2: "tab:orange", 3: "tab:gray", 4: "tab:purple"}


def plot_trajectories(routes: dict[str, dict[str, RouteTrials]], title: str, path: Path) -> Path:
    """Per route: the reference centre line and every trial of each mode (top), and the same trials as
    lateral offset along the route with the lane edges (bottom), where sub-metre differences show.
    Departures are marked x."""
    fig = Figure(figsize=(5 * len(routes), 8))
    axes = fig.subplots(2, len(routes), squeeze=False, gridspec_kw={"height_ratios": (3, 2)})
    for column, (route, modes) in enumerate(routes.items()):
        top, bottom = axes[0][column], axes[1][column]
        first = next(iter(modes.values()))
        top.plot(first.reference[:, 0], first.reference[:, 1], color="black", lw=2.5, label="reference", zorder=1)
        edge = first.lane_width / 2
        for side in (-edge, edge):
            bottom.axhline(side, color="black", lw=1.5, ls="--")
        bottom.axhline(0, color="black", lw=0.8)
        for mode, route_trials in modes.items():
            color, label = MODE_STYLE[mode]
            for i, trial in enumerate(route_trials.trials):
                xy = trial.trajectory()
                top.plot(xy[:, 0], xy[:, 1], color=color, lw=0.9, alpha=0.7, label=label if i == 0 else None)
                progress, lateral = trial.progress(), trial.lateral_offset()
                bottom.plot(progress, lateral, color=color, lw=0.8, alpha=0.7)
                if trial.off_road:
                    top.plot(*xy[-1], marker="x", color=color, ms=8, mew=2)
                    bottom.plot(progress[-1], lateral[-1], marker="x", color=color, ms=8, mew=2)
        top.set_title(route)
        top.set_aspect("equal")
        top.invert_yaxis()  # highway-env's y points down the screen
        top.set_xlabel("x [m]")
        top.set_ylabel("y [m]")
        bottom.set_xlabel("progress along the route [m]")
        bottom.set_ylabel("lateral offset [m] (lane edges dashed)")
    fig.legend(*axes[0][0].get_legend_handles_labels(), loc="lower center", ncol=3, fontsize=8)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    return _save(fig, path)


def plot_confidence(trials: dict[str, Trial], tau: float, title: str, path: Path) -> Path:
    """Per route: confidence and entropy along one trial, the step's correction case as coloured dots, and
    the lateral offset."""
    fig = Figure(figsize=(5 * len(trials), 5.5))
    axes = fig.subplots(2, len(trials), squeeze=False, sharex="col")
    for column, (route, trial) in enumerate(trials.items()):
        steps = trial.steps
        top, bottom = axes[0][column], axes[1][column]
        top.plot(steps["step"], steps["confidence"], color="black", lw=1.2, label="confidence max p")
        top.plot(steps["step"], steps["entropy"] / np.log(11), color="tab:brown", lw=1, label="entropy / ln 11")
        top.axhline(tau, color="black", ls=":", lw=0.8)
        for case, color in CASE_COLORS.items():
            at = steps[steps["case"] == case]
            top.scatter(at["step"], np.full(len(at), 1.04), s=6, color=color, label=f"case {case}")
        top.set_ylim(0, 1.1)
        top.set_title(f"{route} (seed {trial.seed})")
        bottom.plot(steps["step"], steps["lateral_offset"], color="tab:blue", label="lateral offset [m]")
        bottom.plot(steps["step"], steps["regression"], color="tab:red", lw=0.8, label="regression [action]")
        bottom.plot(steps["step"], steps["applied_action"], color="tab:green", lw=0.8, label="applied [action]")
        bottom.set_xlabel("step")
    handles = [h for ax in (axes[0][0], axes[1][0]) for h in ax.get_legend_handles_labels()[0]]
    labels = [label for ax in (axes[0][0], axes[1][0]) for label in ax.get_legend_handles_labels()[1]]
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=7, markerscale=2)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    return _save(fig, path)


def plot_confusion_matrix(matrix: list[list[int]], path: Path) -> Path:
    """The classification head's confusion matrix on the test split (rows: true class)."""
    fig = Figure(figsize=(6.5, 5.5))
    ax = fig.subplots()
    ConfusionMatrixDisplay(np.asarray(matrix)).plot(ax=ax, cmap="Blues", colorbar=True, values_format="d")
    ax.set_xlabel("predicted class")
    ax.set_ylabel("true class")
    ax.set_title("confusion matrix, test split")
    fig.tight_layout()
    return _save(fig, path)


def write_camera_gif(trial: Trial, path: Path, size: int = 192, every: int = 2, fps: int = 10) -> Path:
    """The front camera of a trial with the live confidence bar, case and steering drawn on each frame."""
    frames = []
    for frame, (_, step) in list(zip(trial.frames, trial.steps.iterrows(), strict=False))[::every]:
        image = cv2.resize(frame, (size, size), interpolation=cv2.INTER_NEAREST)
        confident = step["confidence"]
        cv2.rectangle(image, (6, 6), (size - 6, 18), (30, 30, 30), -1)
        color = (60, 200, 60) if confident >= 0.9 else (230, 170, 40) if confident >= 0.5 else (220, 60, 60)
        cv2.rectangle(image, (6, 6), (6 + int((size - 12) * confident), 18), color, -1)
        lines = (f"confidence {confident:.2f}  case {int(step['case'])}", f"steering {step['applied_action']:+.2f}")
        for row, text in enumerate(lines):
            cv2.putText(
                image, text, (6, 32 + 13 * row), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1, cv2.LINE_AA
            )
        frames.append(Image.fromarray(image))
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 * every / fps), loop=0)
    return path


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path
