"""The comparison of a caril-dagger run: departures against expert labels per strategy, paired tests at
the last round (the same evaluation scenarios for every checkpoint), a figure and the report's words."""

from __future__ import annotations

import json
from itertools import combinations
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from caril_policy.dagger.aggregated_dataset import read_round_record
from caril_policy.dagger.rounds import Settings, round_dir
from caril_policy.evaluation.analysis.statistics import paired_departures, t_interval, wilson_interval
from caril_policy.evaluation.reporting.plots import plot_departure_curves
from caril_policy.evaluation.reporting.report import ALPHA

FIGURE = "dagger.png"


def collect_results(settings: Settings, output: Path) -> dict:
    """results.json of a finished run, from the files its rounds wrote: per strategy and round, the
    departures pooled over runs x scenarios (95% Wilson interval), each run's rate and their t interval,
    and the labels used (mean per run); paired tests of the last round by (run, scenario)."""
    runs = [name for name, _ in settings.runs]
    initial = {run: json.loads((output / run / "initial_eval.json").read_text()) for run in runs}
    strategies, final = {}, {"start": _departed(initial)}
    for name in settings.strategies:
        outcomes, labels = [initial], {run: 0 for run in runs}
        records = [None]
        for r in range(1, settings.rounds + 1):
            round_records = {run: read_round_record(round_dir(output, run, name, r) / "labels") for run in runs}
            for run in runs:
                labels[run] += round_records[run]["labels"]
            records.append(round_records | {"labels_so_far": dict(labels)})
            outcomes.append(
                {run: json.loads((round_dir(output, run, name, r) / "eval.json").read_text()) for run in runs}
            )
        strategies[name] = {"rounds": [_round_entry(r, outcomes[r], records[r]) for r in range(settings.rounds + 1)]}
        final[name] = _departed(outcomes[-1])
    paired = {f"{a}__vs__{b}": paired_departures(final[a], final[b]) for a, b in _pairs(settings.strategies)}
    against_start = {name: paired_departures(final[name], final["start"]) for name in settings.strategies}
    return {
        "settings": settings.to_dict(),
        "n_training_runs": len(runs),
        "initial": _pooled(initial),
        "strategies": strategies,
        "paired": paired,
        "against_start": against_start,
    }


def _departed(outcomes: dict[str, dict]) -> pd.Series:
    """Departures of every run's evaluation, indexed by (run, scenario)."""
    pairs = [(run, scenario) for run, o in outcomes.items() for scenario in o["scenarios"]]
    return pd.Series([d for o in outcomes.values() for d in o["departed"]], index=pd.MultiIndex.from_tuples(pairs))


def _pooled(outcomes: dict[str, dict]) -> dict:
    departures = sum(o["departures"] for o in outcomes.values())
    n = sum(o["n"] for o in outcomes.values())
    rates = {run: o["departure_rate"] for run, o in outcomes.items()}
    return {
        "departures": departures,
        "n": n,
        "departure_rate": departures / n,
        "ci95": wilson_interval(departures, n),
        "per_run": rates,
        "per_run_ci95": t_interval(list(rates.values())),
    }


def _round_entry(round_index: int, outcomes: dict[str, dict], records: dict | None) -> dict:
    entry = {"round": round_index, "labels": 0.0} | _pooled(outcomes)
    if records is None:
        return entry
    per_run = [records[run] for run in outcomes]
    return entry | {
        "labels": float(np.mean(list(records["labels_so_far"].values()))),
        "labels_round": float(np.mean([r["labels"] for r in per_run])),
        "labels_expert_driving": float(np.mean([r["labels_expert_driving"] for r in per_run])),
        "visited": float(np.mean([r["visited"] for r in per_run])),
        "visited_expert_share": float(np.mean([r["visited_expert_share"] for r in per_run])),
        "thresholds": {run: records[run]["threshold"] for run in outcomes},
    }


def _pairs(strategies: tuple[str, ...]) -> list[tuple[str, str]]:
    """Every confidence strategy against every other strategy, and dagger against bc."""
    confidence = [s for s in strategies if s.startswith("confidence:")]
    others = [s for s in strategies if s not in confidence]
    baselines = [("dagger", "bc")] if {"dagger", "bc"} <= set(others) else []
    return [*((a, b) for a in confidence for b in others), *combinations(confidence, 2), *baselines]


def plot_curves(results: dict, path: Path) -> Path:
    """Departure rate (95% Wilson interval) against the expert labels used, one line per strategy."""

    lines = {name: ([r["labels"] for r in e["rounds"]], e["rounds"]) for name, e in results["strategies"].items()}
    title = f"data aggregation at equal expert labels, {results['settings']['eval_condition']}"
    return plot_departure_curves(lines, "expert labels added (per training run)", title, path)


def table(results: dict) -> list[str]:
    """Departures per strategy and round, pooled over runs, with each run's rate and the labels used so far."""
    runs = list(results["initial"]["per_run"])
    lines = [
        f"| strategy | round | labels per run | expert-driven labels | departures | rate (95% CI) | "
        f"{' / '.join(runs)} |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, entry in results["strategies"].items():
        for r in entry["rounds"]:
            low, high = r["ci95"]
            expert = f"{r['labels_expert_driving']:.0f}" if "labels_expert_driving" in r else ""
            per_run = " / ".join(f"{100 * rate:.0f}%" for rate in r["per_run"].values())
            lines.append(
                f"| {name} | {r['round']} | {r['labels']:.0f} | {expert} | {r['departures']}/{r['n']} | "
                f"{100 * r['departure_rate']:.0f}% ({100 * low:.0f}-{100 * high:.0f}%) | {per_run} |"
            )
    return lines


def findings(results: dict) -> list[str]:
    """In words: whether confidence-triggered labels beat the others at the last round, with the tests
    (exact McNemar on the (run, scenario) pairs; significance after a Benjamini-Hochberg correction over
    all the pairs tested), and how the last round compares with the starting checkpoints."""
    settings, initial = results["settings"], results["initial"]
    last = {name: entry["rounds"][-1] for name, entry in results["strategies"].items()}
    pairs = list(results["paired"].items())
    adjusted = stats.false_discovery_control([pair["mcnemar_p"] for _, pair in pairs]) if pairs else []
    winners = {}
    lines = []
    for (key, pair), p_adjusted in zip(pairs, adjusted, strict=True):
        a, b = key.split("__vs__")
        if p_adjusted >= ALPHA:
            verdict = "no significant difference"
        else:
            better = a if pair["rescued"] > pair["lost"] else b
            winners.setdefault(better, []).append(b if better == a else a)
            verdict = f"**{better} departs less**"
        lines.append(
            f"- {a} ({last[a]['departures']}/{last[a]['n']}, {last[a]['labels']:.0f} labels per run) vs {b} "
            f"({last[b]['departures']}/{last[b]['n']}, {last[b]['labels']:.0f}): rescued {pair['rescued']}, "
            f"lost {pair['lost']}, exact McNemar p = {pair['mcnemar_p']:.3g} (adjusted {p_adjusted:.3g}): {verdict}."
        )
    confidence = [name for name in last if name.startswith("confidence:")]
    beaten = sorted({loser for name in confidence for loser in winners.get(name, [])} - set(confidence))
    verdict = (
        f"confidence-triggered labels ({', '.join(confidence)}) depart significantly less than {', '.join(beaten)}"
        if beaten
        else f"confidence-triggered labels ({', '.join(confidence)}) beat no other strategy significantly"
    )
    start = []
    for name, pair in results["against_start"].items():
        change = "fewer" if pair["rescued"] > pair["lost"] else "more" if pair["rescued"] < pair["lost"] else "as many"
        significant = "significant" if pair["mcnemar_p"] < ALPHA else "not significant"
        start.append(
            f"{name} {last[name]['departures']}/{last[name]['n']} ({change}; McNemar p = {pair['mcnemar_p']:.3g}, "
            f"{significant})"
        )
    return [
        f"After {settings['rounds']} round(s) of at most {settings['budget']} labels each from each of "
        f"{results['n_training_runs']} training run(s), on the same {settings['eval_scenarios']} "
        f"`{settings['eval_condition']}` scenarios per run (pairs are (run, scenario); {len(pairs)} paired tests "
        f"at {ALPHA} with a Benjamini-Hochberg correction): **{verdict}**."
        if confidence
        else f"After {settings['rounds']} round(s): no confidence strategy was run.",
        f"The starting checkpoints departed in {initial['departures']}/{initial['n']}; after the last round, "
        f"paired with them: {'; '.join(start)}.",
        "",
        *lines,
    ]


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
