"""The report's "Why one head does better" section: from ``results["explain"]``
(:mod:`caril_policy.evaluation.analysis.explain`) a few generated sentences a reader can check against the
table below them, the table (per axis level or condition: each head's and arm's mean |error| against the
expert, Algorithm 1's case shares, the share of steps at the label scale's limit) and its figure."""

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from caril_policy.evaluation.reporting.cells import number
from caril_policy.evaluation.reporting.plots import _save, arm_colors

HEAD_NAMES = {"regression_head": "regression head", "class_head": "class expectation"}
KEPT_REGRESSION = ("1", "3", "4")  # the cases in which Algorithm 1 steers with the regression (or near it)


def _places(explain: dict) -> list[tuple[str, dict]]:
    """(label, entry) per axis level (``axis:level``) and per condition outside the axes."""
    places = []
    for name, value in explain.items():
        if "states_of" in value:
            places.append((name, value))
        else:
            places += [(f"{name} {level}", entry) for level, entry in value.items()]
    return places


def _mae(entry: dict | None) -> str:
    return number(None if entry is None else entry["mean_abs_error"])


def _arms(explain: dict) -> list[str]:
    skip = {"states_of", "cases", "saturation", *HEAD_NAMES}
    return list(dict.fromkeys(key for _, entry in _places(explain) for key in entry if key not in skip))


def explain_table(explain: dict) -> list[str]:
    arms = _arms(explain)
    lines = [
        "| where | states of | regression head | class expectation | "
        + " | ".join(arms)
        + " | cases 1 / 2 / 3 / 4 | at the limit |",
        "|---|---|---|---|" + "---|" * len(arms) + "---|---|",
    ]
    for label, entry in _places(explain):
        cases = " / ".join(f"{100 * entry['cases'][k]['share']:.0f}%" for k in ("1", "2", "3", "4"))
        cells = [_mae(entry.get(arm)) for arm in arms]
        lines.append(
            f"| {label} | {entry['states_of']} | {_mae(entry['regression_head'])} | {_mae(entry['class_head'])} | "
            + " | ".join(cells)
            + f" | {cases} | {100 * entry['saturation']['share']:.0f}% |"
        )
    return lines


def _kept(entry: dict) -> tuple[float, float | None, float | None]:
    """Share of the steps in the cases that keep the regression, and each head's mean |error| there."""
    cases = [entry["cases"][k] for k in KEPT_REGRESSION]
    share = sum(c["share"] for c in cases)

    def mean(head: str) -> float | None:
        pairs = [(c[head]["mean_abs_error"], c[head]["n_steps"]) for c in cases if c[head]["n_steps"]]
        return sum(m * n for m, n in pairs) / sum(n for _, n in pairs) if pairs else None

    return share, mean("regression_head"), mean("class_head")


def _sentence(label: str, first: tuple[str, dict], last: tuple[str, dict]) -> str:
    """One place (``first is last``) or an axis from its first level to its last."""
    (first_level, a), (last_level, b) = first, last
    regression, classes = (_mae(b[head]) for head in HEAD_NAMES)
    if a is not b:
        regression, classes = f"{_mae(a['regression_head'])} -> {regression}", f"{_mae(a['class_head'])} -> {classes}"
    where = f" from {first_level} to {last_level}" if a is not b else ""
    errors = [b[head]["mean_abs_error"] for head in HEAD_NAMES]
    closer = (
        "" if None in errors else f" (the {'class expectation' if errors[1] < errors[0] else 'regression'} is closer)"
    )
    share, kept_regression, kept_classes = _kept(b)
    at = f" at {last_level}" if a is not b else ""
    return (
        f"- **{label}**: at the states {b['states_of']} visited, the regression head's mean |error| against the "
        f"expert{where} is {regression}, the class expectation's {classes}{closer}. Algorithm 1 keeps the "
        f"regression (cases 1, 3, 4) on {100 * share:.0f}% of the steps{at}, where the regression errs "
        f"{number(kept_regression)} and the class expectation {number(kept_classes)}; the needed steering is at the "
        f"label scale's limit (|expert| >= {b['saturation']['limit_action_units']:.3g}) on "
        f"{100 * b['saturation']['share']:.0f}% of them."
    )


def explain_findings(explain: dict) -> list[str]:
    lines = []
    for name, value in explain.items():
        if "states_of" in value:
            lines.append(_sentence(name, (name, value), (name, value)))
        elif value:
            levels = list(value.items())
            lines.append(
                _sentence(name, (f"level {levels[0][0]}", levels[0][1]), (f"level {levels[-1][0]}", levels[-1][1]))
            )
    return lines


def plot_explain(explain: dict, path: Path) -> Path:
    """Mean |error| against the expert per head and arm: a panel per shift axis (against its level) and one
    for the conditions outside the axes."""
    panels = [(name, list(value.items())) for name, value in explain.items() if "states_of" not in value]
    others = [(name, value) for name, value in explain.items() if "states_of" in value]
    if others:
        panels.append(("conditions", others))
    arms = _arms(explain)
    colors = arm_colors(arms)
    fig = Figure(figsize=(4 * len(panels), 3.6))
    axes = np.atleast_1d(fig.subplots(1, len(panels), squeeze=False)[0])
    for ax, (title, entries) in zip(axes, panels, strict=True):
        x = np.arange(len(entries))
        for key in (*HEAD_NAMES, *arms):
            y = [
                np.nan if e.get(key) is None or e[key]["mean_abs_error"] is None else e[key]["mean_abs_error"]
                for _, e in entries
            ]
            style = {"regression_head": ("k", ":"), "class_head": ("k", "--")}.get(key, (colors.get(key), "-"))
            ax.plot(x, y, style[1], marker="o", color=style[0], label=HEAD_NAMES.get(key, key))
        ax.set_xticks(x, [label for label, _ in entries], rotation=30 if title == "conditions" else 0)
        ax.set_title(title)
        ax.set_xlabel("level" if title != "conditions" else "")
        ax.set_ylabel("mean |error| vs expert (action units)")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def explain_section(results: dict, rel: dict) -> list[str]:
    """The section, or nothing when the results hold no explanation."""
    explain = results.get("explain")
    if not explain:
        return []
    lines = [
        "## Why one head does better",
        "",
        "From the per-step logs (no rerun): each head's mean |error| against the expert's steering at the same "
        "states (those the named arm visited), each arm's action error at its own states, the share of steps in "
        "each case of Algorithm 1 and the share whose needed steering is at the label scale's limit (action "
        "units; `explain` in results.json):",
        "",
        *explain_findings(explain),
        "",
        *explain_table(explain),
        "",
    ]
    if "explain" in rel:
        lines += [f"![explain]({rel['explain']})", ""]
    return lines
