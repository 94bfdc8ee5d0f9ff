"""The comparison of a caril-dagger run: departures on the target's evaluation scenarios against expert labels
and against the expert's burden per strategy and round, with run-aware intervals and paired tests (the same
evaluation scenarios for every checkpoint, so outcomes pair by (run, scenario)), two figures and the
report's words.

Intervals and tests come from :mod:`caril_policy.evaluation.analysis.statistics`, as caril-eval's: a
round's departure rate has the two-level bootstrap interval (runs, then scenarios); a pair has McNemar's
counts (descriptive), the run-aware p over the runs' paired differences and the bootstrap interval of the
difference. Every pair tested (each strategy's rounds against the starting checkpoints, the strategies
against each other at the last round) is one family with a Benjamini-Hochberg correction.
"""

from __future__ import annotations

import json
from itertools import combinations
from pathlib import Path

import numpy as np
import pandas as pd

from caril_policy.dagger.aggregated_dataset import read_round_record
from caril_policy.dagger.label_fit import fit_section, fit_sentence, mean_fit
from caril_policy.dagger.rounds import Settings, base_recipe, round_dir, setting, weighting
from caril_policy.evaluation.analysis.statistics import (
    ALPHA,
    adjust_family,
    hierarchical_bootstrap,
    paired_departures,
    run_aware_p,
    significant,
    t_interval,
    tested_p,
)
from caril_policy.evaluation.reporting.plots import plot_departure_curves

FIGURE = "dagger.png"  # departures against expert labels
BURDEN_FIGURE = "dagger_burden.png"  # departures against the expert's burden
INTERVAL = "95% interval over runs and scenarios"


def collect_results(settings: Settings, output: Path) -> dict:
    """results.json of a finished run, from the files its rounds wrote (see the module docs); labels and
    the expert's burden are the means per run, summed over the rounds so far."""
    runs = [name for name, _ in settings.runs]
    initial = {run: _read(output / run / "initial_eval.json") for run in runs}
    start = _departed(initial)
    strategies, last, tests = {}, {}, []
    for name in settings.strategies:
        rounds = [_round_entry(0, initial, None, None)]
        so_far = {"labels": dict.fromkeys(runs, 0), "expert_burden": dict.fromkeys(runs, 0)}
        for r in range(1, settings.rounds + 1):
            here = {run: round_dir(output, run, name, r) for run in runs}
            records = {run: read_round_record(here[run] / "labels") for run in runs}
            for key, values in so_far.items():
                for run in runs:
                    values[run] += records[run][key]
            outcomes = {run: _read(here[run] / "eval.json") for run in runs}
            training = {run: _read(here[run] / "training.json") for run in runs}
            entry = _round_entry(r, outcomes, records, training) | {k: _mean(v) for k, v in so_far.items()}
            entry["label_fit"] = _label_fit({run: here[run] / "fit.json" for run in runs})
            entry["vs_start"] = _paired(_departed(outcomes), start)
            tests.append(entry["vs_start"])
            rounds.append(entry)
            last[name] = _departed(outcomes)
        strategies[name] = {"rounds": rounds}
    paired = {f"{a}__vs__{b}": _paired(last[a], last[b]) for a, b in combinations(settings.strategies, 2)}
    tests += paired.values()
    adjust_family(tests, "secondary")
    return {
        "setting": setting(settings.target),
        "training": _training(settings),
        "settings": settings.to_dict(),
        "n_training_runs": len(runs),
        "initial": strategies[settings.strategies[0]]["rounds"][0],
        "strategies": strategies,
        "paired": paired,
        "against_start": {name: entry["rounds"][-1]["vs_start"] for name, entry in strategies.items()},
    }


def _label_fit(paths: dict[str, Path]) -> dict | None:
    """The runs' mean :func:`~caril_policy.dagger.label_fit.label_fit` of a round."""
    return mean_fit({run: _read(path)["label_fit"] for run, path in paths.items()})


def _read(path: Path) -> dict:
    return json.loads(path.read_text())


def _mean(per_run: dict) -> float:
    return float(np.mean(list(per_run.values())))


def _training(settings: Settings) -> dict:
    """results.json's ``training``: the mode and its settings (the base recipe of the first run)."""
    recipe = base_recipe(settings.runs[0][1])
    entry = {"mode": settings.training, "steps_per_round": settings.steps, "batch_size": recipe["batch_size"]}
    entry |= weighting(settings.label_copies)
    if settings.training == "from_scratch":
        rule = "the base run's steps (at least one pass over the aggregate), learning rate and seed; a fresh network"
        return entry | {"rule": rule, "base_steps": recipe["steps"], "seed": "the base run's"}
    rule = "from the last checkpoint, warm_start_epochs passes over the aggregate at warm_start_lr"
    return entry | {"rule": rule, "lr": settings.warm_start_lr, "epochs": settings.warm_start_epochs}


def _departed(outcomes: dict[str, dict]) -> pd.Series:
    """Departures of every run's evaluation, indexed by (run, scenario)."""
    pairs = [(run, scenario) for run, o in outcomes.items() for scenario in o["scenarios"]]
    index = pd.MultiIndex.from_tuples(pairs, names=["run", "scenario"])
    return pd.Series([d for o in outcomes.values() for d in o["departed"]], index=index, dtype=bool)


def _paired(a: pd.Series, b: pd.Series) -> dict:
    """``a`` against ``b`` (departures on the same (run, scenario) index): McNemar's counts, the per-run
    differences in departure rate (a - b) with the run-aware p, and the difference's bootstrap interval."""
    difference = (a.astype(float) - b.astype(float).reindex(a.index)).rename("departure").reset_index()
    per_run = difference.groupby("run")["departure"].mean()
    pair = paired_departures(a, b.reindex(a.index)) | {
        "departure_difference": hierarchical_bootstrap(difference, "departure"),
        "run_differences": {run: float(d) for run, d in per_run.items()},
        "n_training_runs": len(per_run),
        "run_p": run_aware_p(per_run.tolist(), int(difference["scenario"].nunique())),
    }
    return pair | {"p_value": tested_p(pair), "tested": bool(pair["rescued"] + pair["lost"])}


def _round_entry(round_index: int, outcomes: dict[str, dict], records: dict | None, training: dict | None) -> dict:
    departed = _departed(outcomes)
    frame = departed.astype(float).rename("departure").reset_index()
    rates = {run: float(o["departure_rate"]) for run, o in outcomes.items()}
    entry = {
        "round": round_index,
        "labels": 0.0,
        "expert_burden": 0.0,
        "departures": int(departed.sum()),
        "n": len(departed),
        "departure_rate": float(departed.mean()),
        "ci95": hierarchical_bootstrap(frame, "departure")["ci95"],
        "per_run": rates,
        "per_run_ci95": t_interval(list(rates.values())),
    }
    if records is None:
        return entry
    per_run = list(records.values())
    return entry | {
        "labels_round": float(np.mean([r["labels"] for r in per_run])),
        "labels_expert_driving": float(np.mean([r["labels_expert_driving"] for r in per_run])),
        "visited": float(np.mean([r["visited"] for r in per_run])),
        "visited_expert_share": float(np.mean([r["visited_expert_share"] for r in per_run])),
        "thresholds": {run: record["threshold"] for run, record in records.items()},
        "training_steps": {run: plan["steps"] for run, plan in training.items()},
    }


def plot_curves(results: dict, output: Path) -> list[Path]:
    """Departure rate (run-aware 95% interval) against the expert labels used (``FIGURE``) and against the
    expert's burden (``BURDEN_FIGURE``), one line per strategy, under ``output``."""
    target = results["setting"]["target"]
    paths = []
    for key, figure, xlabel in (
        ("labels", FIGURE, "expert labels added (per training run)"),
        ("expert_burden", BURDEN_FIGURE, "expert burden: steps driven + states labelled (per run)"),
    ):
        lines = {name: ([r[key] for r in e["rounds"]], e["rounds"]) for name, e in results["strategies"].items()}
        title = f"data aggregation on {target}"
        paths.append(plot_departure_curves(lines, xlabel, title, output / figure, interval=INTERVAL))
    return paths


def table(results: dict) -> list[str]:
    """Departures per strategy and round, pooled over runs, with each run's rate, labels and burden so far."""
    runs = list(results["initial"]["per_run"])
    lines = [
        f"| strategy | round | labels per run | expert burden | departures | rate (95% CI) | {' / '.join(runs)} |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, entry in results["strategies"].items():
        for r in entry["rounds"]:
            per_run = " / ".join(f"{100 * rate:.0f}%" for rate in r["per_run"].values())
            lines.append(
                f"| {name} | {r['round']} | {r['labels']:.0f} | {r['expert_burden']:.0f} | {r['departures']}/{r['n']} "
                f"| {_rate(r)} | {per_run} |"
            )
    return lines


def _departs_less(pair: dict, a: str, b: str) -> str | None:
    """The strategy of the pair ``a__vs__b`` that departs significantly less (adjusted), or ``None``."""
    if not significant(pair):
        return None
    return a if pair["lost"] < pair["rescued"] else b


def _verdict(pair: dict, a: str, b: str) -> str:
    less = _departs_less(pair, a, b)
    return "no significant difference" if less is None else f"**{less} departs less**"


def _pair_line(a: str, b: str, pair: dict, last: dict) -> str:
    return (
        f"- {a} ({last[a]['departures']}/{last[a]['n']}, {last[a]['labels']:.0f} labels per run) vs {b} "
        f"({last[b]['departures']}/{last[b]['n']}, {last[b]['labels']:.0f}): rescued {pair['rescued']}, lost "
        f"{pair['lost']}, run-aware p = {pair['p_value']:.3g} (BH-adjusted {pair['p_adjusted']:.3g}; exact McNemar "
        f"p = {pair['mcnemar_p']:.3g}): {_verdict(pair, a, b)}."
    )


def _winner(results: dict, last: dict) -> str:
    """Which strategy departs least at the last round, and whether that is significant against every other."""
    best = min(last, key=lambda name: last[name]["departure_rate"])
    if len(last) < 2:
        return f"one strategy only ({best}): nothing to compare it with"
    beaten, not_beaten = [], []
    for key, pair in results["paired"].items():
        a, b = key.split("__vs__")
        if best in (a, b):
            other = b if a == best else a
            (beaten if _departs_less(pair, a, b) == best else not_beaten).append(other)
    if not not_beaten:
        return f"**{best} wins**: it departs least and significantly less than every other strategy"
    return (
        f"{best} departs least ({last[best]['departures']}/{last[best]['n']}) but **no strategy wins**: not "
        f"significantly less than {', '.join(not_beaten)}"
    )


def describe(results: dict) -> str:
    """One sentence: the setting, the rounds and the training."""
    settings, training, target = results["settings"], results["training"], results["setting"]
    where = (
        "the training distribution"
        if target["name"] == "training_distribution"
        else f"deployment on `{target['target']}`"
    )
    if training["mode"] == "warm_start":
        how = f"warm_start (from the last checkpoint, lr {training['lr']:g}, {training['epochs']:g} passes"
    else:
        steps = training["steps_per_round"] or training["base_steps"]
        how = f"from_scratch (a fresh network, the base run's recipe: {steps} steps or one pass if more"
    how += f", batch {training['batch_size']})"
    copies = training.get("label_copies", 1)  # results written before --label-copies: 1
    if copies > 1:
        how += f", each round's labels weighted {copies}x (appended that many times)"
    return (
        f"Setting: {where} ({target['description']}); {settings['rounds']} round(s) of "
        f"{settings['scenarios_per_round']} roads of its adapt stream with at most {settings['budget']} expert labels "
        f"each (plus their mirrored copies), training on the whole aggregate {how}, from each of "
        f"{results['n_training_runs']} training run(s), evaluated on the same {settings['eval_scenarios']} "
        "evaluation scenarios of the target per run (never driven in a round)."
    )


def _last(results: dict) -> dict:
    return {name: entry["rounds"][-1] for name, entry in results["strategies"].items()}


def verdicts(results: dict) -> list[str]:
    """The answers in words: the sanity check (dagger against bc, where both ran) and which strategy wins after
    the last round (Benjamini-Hochberg over every test of the run)."""
    last, pairs, lines = _last(results), results["paired"], []
    sanity = next((key for key in ("dagger__vs__bc", "bc__vs__dagger") if key in pairs), None)
    if sanity is not None:
        beats = _departs_less(pairs[sanity], *sanity.split("__vs__")) == "dagger"
        lines.append(
            f"Sanity check (the literature: DAgger beats behaviour cloning at equal labels): "
            f"{'**dagger beats bc**' if beats else '**dagger does not beat bc significantly**'} "
            f"(dagger {last['dagger']['departures']}/{last['dagger']['n']}, bc {last['bc']['departures']}/"
            f"{last['bc']['n']})."
        )
        lines += [line for line in [fit_sentence(results)] if line]
    n_tests = len(pairs) + sum(len(e["rounds"]) - 1 for e in results["strategies"].values())
    lines.append(
        f"After the last round ({n_tests} paired tests at {ALPHA}, Benjamini-Hochberg): {_winner(results, last)}."
    )
    return lines


def last_round_table(results: dict) -> list[str]:
    """Each strategy after its last round (and the starting checkpoints): labels and expert burden per run,
    departures pooled over runs with their run-aware interval."""
    start = results["initial"]
    lines = [
        "| strategy | labels per run | expert burden per run | departures | rate (95% CI, runs then scenarios) |",
        "|---|---|---|---|---|",
        f"| start (no round) | 0 | 0 | {start['departures']}/{start['n']} | {_rate(start)} |",
    ]
    for name, r in _last(results).items():
        lines.append(
            f"| {name} | {r['labels']:.0f} | {r['expert_burden']:.0f} | {r['departures']}/{r['n']} | {_rate(r)} |"
        )
    return lines


def _rate(entry: dict) -> str:
    low, high = entry["ci95"]
    return f"{100 * entry['departure_rate']:.0f}% ({100 * low:.0f}-{100 * high:.0f}%)"


def findings(results: dict) -> list[str]:
    """In words: the setting, the sanity check (dagger against bc), which strategy wins, every pair of the last
    round and every strategy against the starting checkpoints (Benjamini-Hochberg over all these tests)."""
    last, pairs = _last(results), results["paired"]
    lines = [
        describe(results),
        "",
        *verdicts(results),
        "",
        *(_pair_line(*key.split("__vs__"), pair, last) for key, pair in pairs.items()),
    ]
    start = results["initial"]
    changes = []
    for name, pair in results["against_start"].items():
        change = "fewer" if pair["lost"] < pair["rescued"] else "more" if pair["lost"] > pair["rescued"] else "as many"
        verdict = "significant" if significant(pair) else "not significant"
        changes.append(
            f"{name} {last[name]['departures']}/{last[name]['n']} ({change}; adjusted p = "
            f"{pair['p_adjusted']:.3g}, {verdict})"
        )
    lines += ["", f"The starting checkpoints departed in {start['departures']}/{start['n']}; after the last round: "
              f"{'; '.join(changes)}."]  # fmt: skip
    return lines


def report(results: dict) -> str:
    """report.md of a caril-dagger run."""
    return "\n".join(
        [
            "# Data aggregation on the target distribution",
            "",
            *findings(results),
            "",
            *table(results),
            "",
            *fit_section(results),
            f"![departures against expert labels]({FIGURE})",
            "",
            f"![departures against the expert's burden]({BURDEN_FIGURE})",
            "",
        ]
    )
