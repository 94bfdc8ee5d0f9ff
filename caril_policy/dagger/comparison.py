"""The comparison of a caril-dagger run: departures against expert labels per strategy, paired tests at
the last round (the same evaluation scenarios for every checkpoint), a figure and the report's words."""

from __future__ import annotations

import json
from itertools import combinations
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from caril_policy.dagger.aggregated_dataset import read_round_record
from caril_policy.dagger.rounds import Settings, round_dir
from caril_policy.evaluation.report import ALPHA
from caril_policy.evaluation.statistics import paired_departures

FIGURE = "dagger.png"
OUTCOME_KEYS = ("departures", "n", "departure_rate", "ci95")


def collect_results(settings: Settings, output: Path) -> dict:
    """results.json of a finished run, from the files its rounds wrote."""
    initial = json.loads((output / "initial_eval.json").read_text())
    strategies, final = {}, {}
    for name in settings.strategies:
        rounds, labels = [{"round": 0, "labels": 0, **{k: initial[k] for k in OUTCOME_KEYS}}], 0
        for r in range(1, settings.rounds + 1):
            here = round_dir(output, name, r)
            record = read_round_record(here / "labels")
            outcome = json.loads((here / "eval.json").read_text())
            labels += record["labels"]
            rounds.append(
                {"round": r, "labels": labels, "labels_round": record["labels"]}
                | {k: record[k] for k in ("visited", "visited_expert_share", "labels_expert_driving", "threshold")}
                | {k: outcome[k] for k in OUTCOME_KEYS}
            )
            final[name] = pd.Series(outcome["departed"], index=outcome["scenarios"])
        strategies[name] = {"rounds": rounds}
    paired = {f"{a}__vs__{b}": paired_departures(final[a], final[b]) for a, b in _pairs(settings.strategies)}
    return {
        "settings": settings.to_dict(),
        "initial": {k: initial[k] for k in OUTCOME_KEYS},
        "strategies": strategies,
        "paired": paired,
    }


def _pairs(strategies: tuple[str, ...]) -> list[tuple[str, str]]:
    """Every confidence strategy against every other strategy, and dagger against bc."""
    confidence = [s for s in strategies if s.startswith("confidence:")]
    others = [s for s in strategies if s not in confidence]
    baselines = [("dagger", "bc")] if {"dagger", "bc"} <= set(others) else []
    return [*((a, b) for a in confidence for b in others), *combinations(confidence, 2), *baselines]


def plot_curves(results: dict, path: Path) -> Path:
    """Departure rate (95% Wilson interval) against the expert labels used, one line per strategy."""
    fig = Figure(figsize=(5.5, 4))
    ax = fig.subplots()
    for name, entry in results["strategies"].items():
        rounds = entry["rounds"]
        x = [r["labels"] for r in rounds]
        y = np.array([r["departure_rate"] for r in rounds])
        errors = np.abs(np.array([r["ci95"] for r in rounds]).T - y)
        ax.errorbar(x, y, yerr=errors, marker="o", capsize=3, label=name)
    settings = results["settings"]
    ax.set_xlabel("expert labels added")
    ax.set_ylabel(f"departure rate, {settings['eval_condition']} (95% Wilson)")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    ax.set_title("data aggregation at equal expert labels")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def table(results: dict) -> list[str]:
    """Departures per strategy and round with the labels used so far."""
    lines = [
        "| strategy | round | labels | expert-driven labels | departures | rate (95% CI) |",
        "|---|---|---|---|---|---|",
    ]
    for name, entry in results["strategies"].items():
        for r in entry["rounds"]:
            low, high = r["ci95"]
            lines.append(
                f"| {name} | {r['round']} | {r['labels']} | {r.get('labels_expert_driving', '')} | "
                f"{r['departures']}/{r['n']} | {100 * r['departure_rate']:.0f}% ({100 * low:.0f}-{100 * high:.0f}%) |"
            )
    return lines


def findings(results: dict) -> list[str]:
    """In words: whether confidence-triggered labels beat the others at the last round, with the tests."""
    settings = results["settings"]
    last = {name: entry["rounds"][-1] for name, entry in results["strategies"].items()}
    lines = [
        f"After {settings['rounds']} round(s) of at most {settings['budget']} labels each, on the same "
        f"{settings['eval_scenarios']} `{settings['eval_condition']}` scenarios (the starting checkpoint: "
        f"{results['initial']['departures']}/{results['initial']['n']} departures):",
        "",
    ]
    for key, pair in results["paired"].items():
        a, b = key.split("__vs__")
        significant = pair["mcnemar_p"] < ALPHA
        if not significant:
            verdict = "no significant difference"
        elif pair["rescued"] > pair["lost"]:
            verdict = f"**{a} is better**"
        else:
            verdict = f"**{b} is better**"
        lines.append(
            f"- {a} ({last[a]['departures']}/{last[a]['n']}, {last[a]['labels']} labels) vs {b} "
            f"({last[b]['departures']}/{last[b]['n']}, {last[b]['labels']} labels): rescued {pair['rescued']}, "
            f"lost {pair['lost']}, exact McNemar p = {pair['mcnemar_p']:.3g}: {verdict} at {ALPHA}."
        )
    return lines


def report(results: dict, figure: str) -> str:
    """report.md of a caril-dagger run."""
    return "\n".join(
        [
            "# Confidence-triggered data aggregation",
            "",
            *findings(results),
            "",
            *table(results),
            "",
            f"![departures against expert labels]({figure})",
            "",
        ]
    )
