"""The report's shift-axes section: per axis a table of every driving arm's departures per severity level
(level 0: the training distribution), whether the expert could drive each level, and each arm's mean over
the shifted levels with its run-aware interval; and the figure of departures against severity."""

from caril_policy.evaluation.reporting.cells import rate_cell


def _mean_cell(summary: dict | None) -> str:
    if not summary or summary["mean_departure_rate"] is None:
        return "–"
    low, high = summary["ci95"]
    return f"**{100 * summary['mean_departure_rate']:.0f}%** [{100 * low:.0f}, {100 * high:.0f}]"


def _drivable(level: dict) -> str:
    return {True: "yes", False: "**no: left out**", None: "unchecked"}[level["drivable"]]


def axis_table(axis: dict, arms: list[str]) -> list[str]:
    """A row per level and a last row of each arm's mean over the summary levels."""
    arms = [arm for arm in arms if any(arm in level["arms"] for level in axis["levels"].values())]
    lines = [
        "| level | condition | expert drives it | " + " | ".join(arms) + " |",
        "|---|---|---|" + "---|" * len(arms),
    ]
    for name, level in axis["levels"].items():
        cells = [rate_cell(level["arms"][arm]) if arm in level["arms"] else "–" for arm in arms]
        lines.append(f"| {name} | {level['condition']} | {_drivable(level)} | " + " | ".join(cells) + " |")
    levels = ", ".join(axis["summary_levels"]) or "none"
    cells = [_mean_cell(axis["summary"].get(arm)) for arm in arms]
    lines.append(f"| mean | over {levels} | | " + " | ".join(cells) + " |")
    return lines


def axes_summary_table(axes: dict, arms: list[str]) -> list[str]:
    """A row per axis: each arm's mean departure rate over the axis' shifted levels, with its interval."""
    if not axes:
        return []
    lines = ["| axis | levels in the mean | " + " | ".join(arms) + " |", "|---|---|" + "---|" * len(arms)]
    for name, axis in axes.items():
        cells = [_mean_cell(axis["summary"].get(arm)) for arm in arms]
        lines.append(f"| {name} | {', '.join(axis['summary_levels']) or 'none'} | " + " | ".join(cells) + " |")
    return lines


def axes_section(results: dict, rel: dict, arms: list[str]) -> list[str]:
    """Every axis that ran, or nothing."""
    axes = results.get("axes") or {}
    if not axes:
        return []
    lines = [
        "## Shift axes",
        "",
        "Each axis changes one factor of the training distribution; level 0 is the training distribution itself "
        "and scenario i of every level is the same road, spawn and disturbance with only that factor moved. "
        "Departures per level (count, rate, 95% Wilson interval over runs x scenarios); the last row is each "
        "arm's mean departure rate over the shifted levels with a 95% bootstrap interval (runs, then scenarios), "
        "the analogue of ImageNet-C's mean corruption error. A level the expert departs on is left out of the "
        "mean (it is not a policy failure).",
        "",
    ]
    for name, axis in axes.items():
        lines += [f"### {name}: {axis['factor']}", "", *axis_table(axis, arms), ""]
        if f"axis_{name}" in rel:
            lines += [f"![{name}]({rel[f'axis_{name}']})", ""]
    return lines
