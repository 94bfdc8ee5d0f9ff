"""Figures of the report: departures per condition and arm, the scenarios, trajectories per road,
confidence and case along a trial, the confusion matrix, and a GIF of the front camera with the live
confidence drawn on it (the paper's Fig. 5). Arms get colours by their position, never by name."""

from pathlib import Path

import cv2
import numpy as np
from matplotlib import colormaps
from matplotlib.colors import to_hex
from matplotlib.figure import Figure
from PIL import Image
from sklearn.metrics import ConfusionMatrixDisplay

from caril_policy.evaluation.analysis.handover_area import SUMMARY, rate_entries
from caril_policy.evaluation.closed_loop.handover import RANDOM_SCORE
from caril_policy.evaluation.closed_loop.rollout import Trial
from caril_policy.sim import Scenario, route_from_spec

CASE_COLORS = {1: "tab:green", 2: "tab:orange", 3: "tab:gray", 4: "tab:purple"}


def arm_colors(arms: list[str]) -> dict[str, str]:
    """A colour per arm, by its position in the experiment's list."""
    palette = ("tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown", "tab:pink", "tab:olive")
    if len(arms) > len(palette):  # matplotlib's 20 distinct colours (repeating only past 20 arms)
        palette = tuple(to_hex(color) for color in colormaps["tab20"].colors)
    return {arm: palette[i % len(palette)] for i, arm in enumerate(arms)}


def plot_trajectories(panels: dict[str, dict[str, list[Trial]]], title: str, path: Path) -> Path:
    """Per road (panel): the reference centre line and every trial of each arm (top), and the same
    trials as lateral offset along the route with the lane edges (bottom), where sub-metre differences
    show. Departures are marked x."""
    arms = list(dict.fromkeys(arm for by_arm in panels.values() for arm in by_arm))
    colors = arm_colors(arms)
    fig = Figure(figsize=(5 * len(panels), 8))
    axes = fig.subplots(2, len(panels), squeeze=False, gridspec_kw={"height_ratios": (3, 2)})
    for column, (name, by_arm) in enumerate(panels.items()):
        top, bottom = axes[0][column], axes[1][column]
        spec = next(iter(by_arm.values()))[0].scenario.route
        reference = route_from_spec(spec).centre_line
        top.plot(reference[:, 0], reference[:, 1], color="black", lw=2.5, label="reference", zorder=1)
        for side in (-spec.lane_width / 2, spec.lane_width / 2):
            bottom.axhline(side, color="black", lw=1.5, ls="--")
        bottom.axhline(0, color="black", lw=0.8)
        for arm, trials in by_arm.items():
            for i, trial in enumerate(trials):
                xy = trial.trajectory()
                top.plot(xy[:, 0], xy[:, 1], color=colors[arm], lw=0.9, alpha=0.7, label=arm if i == 0 else None)
                progress, lateral = trial.progress(), trial.lateral_offset()
                bottom.plot(progress, lateral, color=colors[arm], lw=0.8, alpha=0.7)
                if trial.off_road:
                    top.plot(*xy[-1], marker="x", color=colors[arm], ms=8, mew=2)
                    bottom.plot(progress[-1], lateral[-1], marker="x", color=colors[arm], ms=8, mew=2)
        top.set_title(f"{name}: {spec.describe()}", fontsize=8)
        top.set_aspect("equal")
        top.invert_yaxis()  # highway-env's y points down the screen
        top.set_xlabel("x [m]")
        top.set_ylabel("y [m]")
        bottom.set_xlabel("progress along the route [m]")
        bottom.set_ylabel("lateral offset [m] (lane edges dashed)")
    fig.legend(*axes[0][0].get_legend_handles_labels(), loc="lower center", ncol=len(arms) + 1, fontsize=8)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    return _save(fig, path)


def plot_departures(conditions: dict[str, dict], arms: list[str], path: Path) -> Path:
    """Departure rate of every arm in every condition with its 95% Wilson interval."""
    colors = arm_colors(arms)
    legend_columns = 1 + len(arms) // 12
    fig = Figure(figsize=(3 + 1.4 * len(conditions) + 1.5 * legend_columns, 4))
    ax = fig.subplots()
    width = 0.8 / len(arms)
    missing = {"departure_rate": np.nan, "ci95": [np.nan, np.nan]}  # an arm that did not run in a condition
    for i, arm in enumerate(arms):
        rates = np.array([c["arms"].get(arm, missing)["departure_rate"] for c in conditions.values()])
        intervals = np.array([c["arms"].get(arm, missing)["ci95"] for c in conditions.values()])
        x = np.arange(len(conditions)) + (i - (len(arms) - 1) / 2) * width
        errors = np.abs(intervals.T - rates)
        ax.bar(x, rates, width, color=colors[arm], label=arm, yerr=errors, capsize=3, error_kw={"lw": 1})
    ax.set_xticks(np.arange(len(conditions)), list(conditions))
    ax.set_ylabel("departure rate (95% Wilson interval)")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), ncols=legend_columns)  # beside the bars
    ax.set_title("departures per condition and arm, all training runs and scenarios")
    fig.tight_layout()
    return _save(fig, path)


def plot_scenario_grid(suites: dict[str, list[Scenario]], path: Path, per_suite: int = 8) -> Path:
    """The first scenarios of each suite: each road's centre line from the spawn (dot) to the goal."""
    fig = Figure(figsize=(2.2 * per_suite, 2.4 * len(suites)))
    axes = fig.subplots(len(suites), per_suite, squeeze=False)
    for row, (suite, scenarios) in enumerate(suites.items()):
        for column in range(per_suite):
            ax = axes[row][column]
            ax.set_xticks([])
            ax.set_yticks([])
            if column >= len(scenarios):
                ax.set_axis_off()
                continue
            scenario = scenarios[column]
            line = route_from_spec(scenario.route).centre_line
            ax.plot(line[:, 0], line[:, 1], color="black", lw=1.5)
            ax.plot(*line[0], "o", color="tab:green", ms=4)
            ax.set_aspect("equal")
            ax.invert_yaxis()
            ax.set_title(f"{scenario.key}\nlane {scenario.route.lane_width:g} m", fontsize=7)
        axes[row][0].set_ylabel(suite)
    fig.suptitle("the first scenarios of each suite (start: green dot)")
    fig.tight_layout()
    return _save(fig, path)


def plot_reliability(calibration: dict, path: Path) -> Path:
    """Reliability diagrams of the first training run, one panel per split: accuracy against mean
    confidence per confidence bin, before and after temperature scaling (the diagonal is calibrated)."""
    fig = Figure(figsize=(3.6 * len(calibration), 3.6))
    axes = fig.subplots(1, len(calibration), squeeze=False)[0]
    for ax, (split, c) in zip(axes, calibration.items(), strict=True):
        first = next(iter(c["runs"].values()))
        ax.plot([0, 1], [0, 1], color="black", lw=0.8, ls=":")
        for key, color, label in (("before", "tab:red", "T = 1"), ("after", "tab:blue", f"T = {c['temperature']:.2f}")):
            curve = first[key]["reliability"]
            ax.plot(
                curve["confidence"],
                curve["accuracy"],
                "o-",
                color=color,
                ms=3,
                label=f"{label}, ECE {first[key]['ece']:.3f}",
            )
        ax.set_title(split)
        ax.set_xlabel("confidence (max p)")
        ax.set_ylabel("accuracy")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.legend(fontsize=7)
    fig.suptitle("reliability of the classification head (first training run)")
    fig.tight_layout()
    return _save(fig, path)


def plot_risk_coverage(uncertainty: dict, path: Path) -> Path:
    """Risk-coverage curves of every score, one panel per split (mean over training runs)."""
    fig = Figure(figsize=(3.8 * len(uncertainty), 3.6))
    axes = fig.subplots(1, len(uncertainty), squeeze=False)[0]
    for ax, (split, scores) in zip(axes, uncertainty.items(), strict=True):
        for score, entry in scores.items():
            curve = entry["risk_coverage"]
            ax.plot(np.linspace(0, 1, len(curve)), curve, label=f"{score} (AURC {entry['aurc']:.3f})")
        ax.set_title(split)
        ax.set_xlabel("coverage (share of frames kept, most confident first)")
        ax.set_ylabel("mean |regression error| of kept frames")
        ax.legend(fontsize=6)
    fig.suptitle("risk-coverage: lower is better")
    fig.tight_layout()
    return _save(fig, path)


def plot_auroc(uncertainty: dict, path: Path) -> Path:
    """AUROC of each score at flagging an error above one bin, per split, with the interval over runs."""
    splits = list(uncertainty)
    scores = list(dict.fromkeys(score for split in splits for score in uncertainty[split]))
    fig = Figure(figsize=(1.5 + 1.6 * len(splits), 3.8))
    ax = fig.subplots()
    width = 0.8 / len(scores)
    for i, score in enumerate(scores):
        entries = [uncertainty[split].get(score) or {"auroc": None} for split in splits]
        values = np.array([np.nan if e["auroc"] is None else e["auroc"] for e in entries])
        intervals = np.array([e.get("auroc_ci95") or [v, v] for e, v in zip(entries, values, strict=True)], float)
        x = np.arange(len(splits)) + (i - (len(scores) - 1) / 2) * width
        ax.bar(x, values, width, label=score, yerr=np.abs(intervals.T - values), capsize=2, error_kw={"lw": 0.8})
    ax.axhline(0.5, color="black", lw=0.8, ls=":")
    ax.set_xticks(np.arange(len(splits)), splits)
    ax.set_ylim(0, 1)
    ax.set_ylabel("AUROC, error > one bin")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def plot_departure_curves(
    curves: dict[str, tuple[list[float], list[dict]]],
    xlabel: str,
    title: str,
    path: Path,
    dashed: tuple = (),
    interval: str = "95% Wilson interval",
) -> Path:
    """Departure rate with its ``interval`` (each entry's ``departure_rate`` and ``ci95``) against ``x``, one
    line per name of ``curves`` (name -> (x, entries)); the names in ``dashed`` dashed."""
    fig = Figure(figsize=(5.5, 4))
    ax = fig.subplots()
    for name, (x, entries) in curves.items():
        y = np.array([e["departure_rate"] for e in entries])
        errors = np.abs(np.array([e["ci95"] for e in entries]).T - y)
        ax.errorbar(x, y, yerr=errors, marker="o", capsize=3, ls="--" if name in dashed else "-", label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(f"departure rate ({interval})")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_axis(name: str, axis: dict, arms: list[str], path: Path) -> Path:
    """Departure rate against the severity level of one shift axis, a line per driving arm with its 95%
    Wilson band (the expert dashed: the ceiling); levels the expert departs on are named on the x axis."""
    levels = axis["levels"]
    colors = arm_colors(arms)
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    for arm in arms:
        points = [(int(k), level["arms"][arm]) for k, level in levels.items() if arm in level["arms"]]
        if not points:
            continue
        x = [k for k, _ in points]
        y = np.array([e["departure_rate"] for _, e in points])
        low, high = np.array([e["ci95"] for _, e in points]).T
        style = "--" if arm == "expert" else "-"
        ax.plot(x, y, style, marker="o", color=colors[arm], label=arm)
        ax.fill_between(x, low, high, color=colors[arm], alpha=0.12, lw=0)
    flagged = [k for k, level in levels.items() if level["drivable"] is False]
    ax.set_xticks([int(k) for k in levels])
    ax.set_xlabel(
        f"{name} level (0: training distribution)" + (f"; expert departs at {', '.join(flagged)}" if flagged else "")
    )
    ax.set_ylabel("departure rate (95% Wilson band)")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(f"{name}: {axis['factor']}")
    fig.tight_layout()
    return _save(fig, path)


def plot_handover(curves: dict, condition: str, path: Path) -> Path:
    """Departure rate against the share of the distance the expert drove, one curve per hand-over score over
    its target rates, from the policy alone (share 0) to the expert alone (share 1) where the results have those
    anchors, the area in the legend; the random hand-over dashed."""
    lines = {}
    for score, curve in curves.items():
        entries = list(rate_entries(curve).values())
        shares = [e["expert_share"]["mean"] or 0.0 for e in entries]
        summary = curve.get(SUMMARY)
        if summary:
            order = np.argsort(shares, kind="stable")
            entries = [summary["policy_alone"], *(entries[i] for i in order), summary["expert_alone"]]
            shares = [0.0, *(shares[i] for i in order), 1.0]
            score = f"{score} (area {summary['area']:.3f})"
        lines[score] = (shares, entries)
    xlabel = "share of the distance the expert drove"
    dashed = tuple(name for name in lines if name.startswith(RANDOM_SCORE))
    return plot_departure_curves(lines, xlabel, f"hand-over trade-off, {condition}", path, dashed=dashed)


def plot_confidence(trials: dict[str, Trial], tau: float, title: str, path: Path) -> Path:
    """Per panel: confidence and entropy along one trial, the step's correction case as coloured dots, and
    the lateral offset."""
    fig = Figure(figsize=(5 * len(trials), 5.5))
    axes = fig.subplots(2, len(trials), squeeze=False, sharex="col")
    for column, (name, trial) in enumerate(trials.items()):
        steps = trial.steps
        top, bottom = axes[0][column], axes[1][column]
        top.plot(steps["step"], steps["confidence"], color="black", lw=1.2, label="confidence max p")
        top.plot(steps["step"], steps["entropy"] / np.log(11), color="tab:brown", lw=1, label="entropy / ln 11")
        top.axhline(tau, color="black", ls=":", lw=0.8)
        for case, color in CASE_COLORS.items():
            at = steps[steps["case"] == case]
            top.scatter(at["step"], np.full(len(at), 1.04), s=6, color=color, label=f"case {case}")
        top.set_ylim(0, 1.1)
        top.set_title(f"{name} (seed {trial.seed})", fontsize=9)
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
        if np.isfinite(confident):  # an arm without a confidence logs NaN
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
