"""The readable report (report.md) of a caril-eval run, written from its results.json content."""

from pathlib import Path

from caril_policy.evaluation.experiment import MODES

WITH, WITHOUT = MODES[True], MODES[False]
SHAPE_LABELS = {"frechet": "Fréchet [m]", "dtw": "DTW [m]", "area": "ABC [m²]", "curve_length": "CL"}


def _number(value) -> str:
    if value is None:
        return "–"
    return f"{value:.0f}" if abs(value) >= 100 else f"{value:.2f}" if abs(value) >= 1 else f"{value:.3f}"


def _shape_table(results: dict, statistic: str) -> list[str]:
    header = "| route | " + " | ".join(f"{label} w/ | w/o" for label in SHAPE_LABELS.values()) + " |"
    lines = [header, "|---" * (1 + 2 * len(SHAPE_LABELS)) + "|"]
    rows = [*results["routes"].items(), ("**overall**", results["overall"])]
    for route, modes in rows:
        cells = [f"{_number(modes[m][f'{k}_{statistic}'])}" for k in SHAPE_LABELS for m in (WITH, WITHOUT)]
        lines.append(f"| {route} | " + " | ".join(cells) + " |")
    return lines


def _classification(classification: dict) -> list[str]:
    lines = ["| class | precision | recall | F1 | support |", "|---|---|---|---|---|"]
    for name, row in classification["per_class"].items():
        lines.append(
            f"| {name} | {row['precision']:.3f} | {row['recall']:.3f} | {row['f1-score']:.3f} | {row['support']:.0f} |"
        )
    for name, key in (("macro avg", "macro_avg"), ("weighted avg", "weighted_avg")):
        row = classification[key]
        lines.append(
            f"| **{name}** | {row['precision']:.3f} | {row['recall']:.3f} | {row['f1-score']:.3f} |"
            f" {row['support']:.0f} |"
        )
    lines += [
        "",
        f"Accuracy **{classification['accuracy']:.4f}** on {classification['support']} test frames; regression MAE "
        f"{classification['regression_mae_model_units']:.4f} in model units "
        f"({classification['regression_mae_action_units']:.4f} in action units).",
    ]
    return lines


def _driving_table(checkpoints: dict) -> list[str]:
    lines = [
        "| checkpoint | condition | mode | departures | completed | completion | mean abs lateral [m] |"
        " Fréchet all / completed [m] | case 1 / 2 / 3 / 4 share | rescued / lost |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, checkpoint in checkpoints.items():
        for condition, results in checkpoint["conditions"].items():
            paired = results["paired"]
            for mode in (WITHOUT, WITH):
                s = results["overall"][mode]
                cases = " / ".join(f"{s[f'case{c}_share_mean']:.2f}" for c in (1, 2, 3, 4))
                pairs = f"{paired['rescued']} / {paired['lost']}" if mode == WITH else ""
                lines.append(
                    f"| {name} | {condition} | {mode.replace('_', ' ')} | {s['departures']}/{s['n_runs']} |"
                    f" {s['n_completed']} | {s['completion_mean']:.3f} | {s['mean_abs_lateral_mean']:.3f} |"
                    f" {_number(s['frechet_mean'])} / {_number(s['frechet_completed_mean'])} | {cases} | {pairs} |"
                )
    return lines


def _findings(checkpoints: dict) -> list[str]:
    """Plain statements read off the numbers, whatever they show."""
    lines = []
    for name, checkpoint in checkpoints.items():
        for condition, results in checkpoint["conditions"].items():
            with_, without = results["overall"][WITH], results["overall"][WITHOUT]
            paired = results["paired"]
            verdict = (
                "helped"
                if paired["rescued"] > paired["lost"]
                else "hurt"
                if paired["rescued"] < paired["lost"]
                else "made no difference to departures"
            )
            lines.append(
                f"- **{name}, {condition}**: departures {without['departures']} → {with_['departures']} of "
                f"{with_['n_runs']} (rescued {paired['rescued']}, lost {paired['lost']}): the correction {verdict}. "
                f"Mean Fréchet {_number(without['frechet_mean'])} → {_number(with_['frechet_mean'])} m over all runs, "
                f"{_number(without['frechet_completed_mean'])} → {_number(with_['frechet_completed_mean'])} m over "
                f"completed runs. Steps in case 2 (the class bin overrides the regression): "
                f"{with_['case2_share_mean']:.1%}; in case 4 (zero-mean jitter around the regression): "
                f"{with_['case4_share_mean']:.1%}."
            )
    return lines


def write_report(results: dict, figures: dict[str, Path], path: Path) -> Path:
    """Markdown report: setup, Table III, Tables IV-VI for the final checkpoint, all conditions, findings."""
    setup = results["setup"]
    final = setup["final_checkpoint"]
    rel = {key: figure.relative_to(path.parent).as_posix() for key, figure in figures.items()}
    lines = [
        "# CARIL closed-loop evaluation",
        "",
        f"Checkpoints: {', '.join(f'`{n}` ({p})' for n, p in setup['checkpoints'].items())}; the final one is "
        f"`{final}`. Test world: {setup['world']['town']}, routes {', '.join(setup['routes'])}, "
        f"{setup['trials']} trials per route (seeds {setup['seeds'][0]}-{setup['seeds'][-1]}, spawn offset up to "
        f"{setup['world']['initial_offset']} m), each with and without correction on the same seeds. Conditions: "
        + "; ".join(f"**{n}**: {d}" for n, d in setup["conditions"].items())
        + ".",
        "",
        "Route similarity compares the trajectory (cut where it crosses the goal) with the lane centre line from "
        f"the spawn point to the goal, both resampled by arc length to {setup['n_points']} points, so DTW is a sum "
        f"over {setup['n_points']} matched points. Std is the population std over trials. Runs that leave the lane "
        "end early and are compared, partial, with the whole reference; the *completed* columns keep only runs "
        "that reached the goal on the lane. A random spawn offset makes the start dominate Fréchet for "
        "good drivers (it is at least the offset).",
        "",
        "## What the numbers say",
        "",
        *_findings(results["checkpoints"]),
        "",
        f"## Classification head on the test split, checkpoint `{final}` (paper Table III)",
        "",
        *_classification(results["classification"]),
        "",
        f"![confusion matrix]({rel['confusion_matrix']})",
        "",
        f"## Route similarity, nominal condition, checkpoint `{final}` (paper Tables IV-VI)",
        "",
        "Means:",
        "",
        *_shape_table(results, "mean"),
        "",
        "Standard deviations:",
        "",
        *_shape_table(results, "std"),
        "",
        "## Driving in every condition",
        "",
        *_driving_table(results["checkpoints"]),
        "",
        "## Figures",
        "",
    ]
    for key, link in rel.items():
        if key != "confusion_matrix":
            lines += [f"![{key}]({link})", ""]
    lines += ["All numbers: `results.json`; one row per trial: `trials.csv`; per-step logs: `trials/`.", ""]
    path.write_text("\n".join(lines))
    return path
