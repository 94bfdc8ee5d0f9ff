"""The readable report (report.md) of a caril-eval run, written from its results.json content.

Every table is generated from the results: rows are the conditions, arms and runs the run had, and
the words about significance come from the intervals and p-values, never typed by hand.
"""

from pathlib import Path

import numpy as np

from caril_policy.evaluation.analysis.handover_area import SUMMARY, rate_entries
from caril_policy.evaluation.analysis.statistics import ALPHA, CORRECTIONS, FAMILIES, PRIMARY_PAIRS, significant
from caril_policy.evaluation.closed_loop.arm_names import driving_arms, is_handover, policy_arms
from caril_policy.evaluation.closed_loop.handover import RANDOM_SCORE
from caril_policy.evaluation.reporting.axes_section import axes_section
from caril_policy.evaluation.reporting.cells import departure_rate, interval, number, points, rate_cell
from caril_policy.evaluation.reporting.explain_section import explain_section
from caril_policy.evaluation.reporting.improved_section import improved_lines

SHAPE_LABELS = {"frechet": "Fréchet [m]", "dtw": "DTW [m]", "area": "ABC [m²]", "curve_length": "CL"}


def departures_table(conditions: dict, arms: list[str]) -> list[str]:
    lines = ["| condition | scenarios × runs | " + " | ".join(arms) + " |", "|---|---|" + "---|" * len(arms)]
    for name, condition in conditions.items():
        cells = [rate_cell(condition["arms"][arm]) if arm in condition["arms"] else "–" for arm in arms]
        lines.append(
            f"| {name} | {condition['n_scenarios']} × {condition['n_training_runs']} | " + " | ".join(cells) + " |"
        )
    return lines


def _pairs(conditions: dict, first: str | None = None):
    """(condition, a, b, pair) of every compared pair, or only those whose a is ``first``."""
    for name, condition in conditions.items():
        for key, pair in condition["paired"].items():
            if "__vs__" in key and (first is None or key.split("__vs__")[0] == first):
                yield name, *key.split("__vs__"), pair


def _no_discordant(pair: dict) -> bool:
    """The two arms depart in exactly the same trials (e.g. neither ever does): nothing to test."""
    return pair["rescued"] + pair["lost"] == 0


def paired_table(conditions: dict, first: str | None = None, handover: bool = False) -> list[str]:
    """One row per compared pair (of driving arms, or of hand-over arms with ``handover``) whose departures
    differ in some trial; the pairs of a condition that depart in the same trials are one line after it."""
    lines = [
        "| condition | a vs b | family | pairs | rescued (b off, a on) | lost (a off, b on) | McNemar p (pooled) |"
        " run-aware p | adjusted p | departures a − b | Fréchet a − b [m] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    clean: dict[str, int] = {}
    for name, a, b, pair in _pairs(conditions, first):
        if (is_handover(a) or is_handover(b)) != handover:
            continue
        if _no_discordant(pair):
            clean[name] = clean.get(name, 0) + 1
            continue
        adjusted, run_p = pair.get("p_adjusted"), pair.get("run_p")
        lines.append(
            f"| {name} | {a} vs {b} | {pair.get('family', '–')} | {pair['n_pairs']} | {pair['rescued']} | "
            f"{pair['lost']} | {pair['mcnemar_p']:.3g} | {'–' if run_p is None else f'{run_p:.3g}'} | "
            f"{'–' if adjusted is None else f'{adjusted:.3g}'} | "
            f"{points(pair.get('departure_difference'))} | {interval(pair['frechet_difference'])} |"
        )
    if len(lines) == 2:
        lines = []
    for name, count in clean.items():
        lines += ["", f"{name}: {count} pair(s) of arms depart in exactly the same trials: nothing to test."]
    return lines


def _test_numbers(results: dict, name: str, a: str, b: str, test: dict) -> str:
    where = f"{name} (mean over its levels)" if name in results.get("axes", {}) else name
    difference = points({"mean": test["difference"], "ci95": test["ci95"]})
    rate_a, rate_b = (departure_rate(results, name, arm) for arm in (a, b))
    return (
        f"{where} ({100 * rate_a:.0f}% vs {100 * rate_b:.0f}%, difference {difference}, adjusted p = "
        f"{test['p_adjusted']:.2g})"
    )


def _per_run(results: dict, name: str, key: str, test: dict) -> str:
    differences = test.get("run_differences")
    if differences is None:  # a condition's pair: its per-run differences are in the pair
        differences = results["conditions"][name]["paired"][key].get("run_differences", {})
    return ", ".join(f"{100 * d:+.0f}" for d in differences.values())


def primary_findings(results: dict) -> list[str]:
    """One line per primary pair (statistics.PRIMARY_PAIRS) that ran: on each axis' summary and each condition
    outside an axis, where its difference is significant, where not (with the per-run differences), and
    where neither arm departs."""
    lines = []
    for a, b in PRIMARY_PAIRS:
        key = f"{a}__vs__{b}"
        tests = results.get("primary", {}).get(key)
        if not tests:
            continue
        parts = {"significant": [], "not significant": [], "no paired trial differs": []}
        for name, test in tests.items():
            if not test["tested"]:
                parts["no paired trial differs"].append(name)
            elif significant(test):
                less = a if test["difference"] < 0 else b
                parts["significant"].append(f"{_test_numbers(results, name, a, b, test)}: {less} departs less")
            else:
                per_run = _per_run(results, name, key, test)
                parts["not significant"].append(
                    _test_numbers(results, name, a, b, test) + (f", per run {per_run} pp" if per_run else "")
                )
        said = ". ".join(
            f"{verdict.capitalize()} in " + (", " if verdict.startswith("no ") else "; in ").join(items)
            for verdict, items in parts.items()
            if items
        )
        lines.append(f"- **{a} vs {b}** (primary). {said}.")
    return lines


def extremes_line(conditions: dict, arms: list[str]) -> str:
    """The best and worst policy arm per condition with departures; the conditions where none departs."""
    parts, quiet = [], []
    for name, condition in conditions.items():
        rates = {arm: condition["arms"][arm]["departure_rate"] for arm in policy_arms(arms) if arm in condition["arms"]}
        if not any(rates.values()):
            quiet.append(name)
            continue
        low, high = min(rates.values()), max(rates.values())
        if low == high:
            parts.append(f"{name}: every arm {100 * low:.0f}%")
            continue
        best = ", ".join(arm for arm, rate in rates.items() if rate == low)
        worst = ", ".join(arm for arm, rate in rates.items() if rate == high)
        parts.append(f"{name}: best {best} ({100 * low:.0f}%), worst {worst} ({100 * high:.0f}%)")
    text = "- Departure rates, " + ("; ".join(parts) if parts else "no arm departs in any condition")
    return text + (f"; no arm departs in {', '.join(quiet)}." if quiet and parts else ".")


def confidence_line(uncertainty: dict) -> str | None:
    """How the paper's confidence (max p) does as an error detector against the best score, per split."""
    parts = []
    for split, scores in uncertainty.items():
        own = scores.get("one_minus_max_p", {}).get("auroc")
        ranked = sorted((s for s in scores if scores[s]["auroc"] is not None), key=lambda s: -scores[s]["auroc"])
        if own is None or not ranked:
            continue
        parts.append(f"{split} {own:.2f} (best: {ranked[0]} {scores[ranked[0]]['auroc']:.2f})")
    if not parts:
        return None
    return (
        "- The paper's confidence as a detector of regression errors above one bin, AUROC of 1 − max p "
        "(0.5 = chance): " + "; ".join(parts) + "."
    )


def summary(results: dict) -> list[str]:
    """The answer first (at most ~10 lines): the primary comparisons, the improved correction's choice and
    verdict, the best and worst arm per condition, the paper's confidence as an error detector, and the rule
    behind "significant"."""
    conditions, arms = results["conditions"], list(results["arms"])
    setup = results["setup"]
    confidence = confidence_line(results["uncertainty"])
    return [
        *primary_findings(results),
        *improved_lines(results),
        extremes_line(conditions, arms),
        *([confidence] if confidence else []),
        f"- {setup['n_training_runs']} training run(s) x {setup['scenarios_per_condition']} scenarios per condition, "
        f"paired by (run, scenario). *Significant* means: the run-aware p (a t-test over training runs of the "
        f"per-run paired difference in departure rate: runs are the units, {setup['n_training_runs']} runs give "
        f"{max(setup['n_training_runs'] - 1, 0)} degrees of freedom) adjusted within its family is below "
        f"{ALPHA} (primary: the pairs above on each axis' mean and each condition outside an axis, "
        f"{CORRECTIONS[FAMILIES['primary']]}; all others: {CORRECTIONS[FAMILIES['secondary']]}).",
    ]


def shape_table(conditions: dict, arms: list[str]) -> list[str]:
    lines = [
        "| condition | arm | completion | mean abs lateral [m] | Fréchet all [m] | Fréchet completed [m] |"
        " DTW all [m] |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, condition in conditions.items():
        for arm in (arm for arm in arms if arm in condition["arms"]):
            s = condition["arms"][arm]
            lines.append(
                f"| {name} | {arm} | {interval(s['completion'])} | {interval(s['mean_abs_lateral'])} | "
                f"{interval(s['frechet'])} | {interval(s['frechet_completed'])} | {interval(s['dtw'])} |"
            )
    return lines


def runs_table(conditions: dict, arms: list[str]) -> list[str]:
    lines = [
        "| condition | run | " + " | ".join(f"{arm} departures" for arm in arms) + " |",
        "|---|---|" + "---|" * len(arms),
    ]
    for name, condition in conditions.items():
        for run, by_arm in condition["runs"].items():
            cells = [f"{by_arm[arm]['departures']}/{by_arm[arm]['n_trials']}" if arm in by_arm else "–" for arm in arms]
            lines.append(f"| {name} | {run} | " + " | ".join(cells) + " |")
    return lines


def spread_line(spread: dict) -> str:
    return (
        f"Over the training runs: accuracy {interval(spread['accuracy'])}, macro F1 {interval(spread['macro_f1'])}, "
        f"regression MAE {interval(spread['regression_mae_model_units'])} (model units); "
        "mean with a 95% Student-t interval over runs."
    )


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


def paper_tables(condition: dict, arms: list[str]) -> list[str]:
    """Tables IV-VI: route similarity per route type and arm, means (std) over every trial."""
    header = "| route | arm | " + " | ".join(SHAPE_LABELS.values()) + " | departures |"
    lines = [header, "|---|---|" + "---|" * (len(SHAPE_LABELS) + 1)]
    rows = [*condition["routes"].items(), ("**overall**", condition["overall"])]
    for route, by_arm in rows:
        for arm in (arm for arm in arms if arm in by_arm):
            s = by_arm[arm]
            cells = [f"{number(s[f'{k}_mean'])} ({number(s[f'{k}_std'])})" for k in SHAPE_LABELS]
            lines.append(f"| {route} | {arm} | " + " | ".join(cells) + f" | {s['departures']}/{s['n_runs']} |")
    return lines


def _paper_section(conditions: dict, headline: str | None, arms: list[str], n_points: int) -> list[str]:
    """Tables IV-VI for the ``paper`` condition (``headline``), or a line saying it did not run."""
    if headline is None:
        return [
            "## Route similarity on the paper's routes (paper Tables IV-VI)",
            "",
            "Not evaluated: the paper's tables are of its three routes, the `paper` condition, which this evaluation "
            "did not run (add it to `--conditions`). Each condition's route similarity is in the tables above.",
        ]
    return [
        f"## Route similarity, condition `{headline}` (paper Tables IV-VI)",
        "",
        f"Means (population std) over all trials and runs; curves resampled by arc length to {n_points} points, so "
        "DTW is a sum over that many matched points.",
        "",
        *paper_tables(conditions[headline], arms),
    ]


def distributions_table(distributions: dict) -> list[str]:
    lines = [
        "| suite | lane width [m] | turns | radius [m] | arc [deg] | straights [m] | meaning |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, d in distributions.items():
        cells = [f"{lo:g}-{hi:g}" for lo, hi in (d["lane_width"], d["turns"], d["radius"], d["degrees"], d["straight"])]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {d['description']} |")
    return lines


CARIL_SCORES = ("one_minus_max_p", "entropy", "disagreement")  # the scores CARIL's own network gives
BASELINE_SCORES = ("mc_dropout", "mc_std"), ("ensemble", "ensemble_std")


def calibration_table(calibration: dict) -> list[str]:
    lines = [
        "| split | T (fitted on validation) | ECE | ECE after T | NLL | NLL after T | Brier | Brier after T |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for split, c in calibration.items():
        cells = [c[k] for k in ("temperature", "ece", "ece_temperature", "nll", "nll_temperature", "brier")]
        lines.append(f"| {split} | " + " | ".join(number(v) for v in [*cells, c["brier_temperature"]]) + " |")
    return lines


def _score_interval(entry: dict, key: str) -> str:
    return interval({"mean": entry[key], "ci95": entry.get(f"{key}_ci95")})


def uncertainty_table(uncertainty: dict) -> list[str]:
    lines = [
        "| split | score | AUROC | AUPRC | AURC | frames with error > 1 bin | AUROC, own misclassification |",
        "|---|---|---|---|---|---|---|",
    ]
    for split, scores in uncertainty.items():
        for score, e in scores.items():
            own = _score_interval(e, "misclassification_auroc") if "misclassification_auroc" in e else "–"
            lines.append(
                f"| {split} | {score} | {_score_interval(e, 'auroc')} | {_score_interval(e, 'auprc')} | "
                f"{_score_interval(e, 'aurc')} | {100 * e['error_rate']:.1f}% | {own} |"
            )
    return lines


def msp_findings(uncertainty: dict) -> list[str]:
    """Per split: max p as the detector of the classifier's own mistakes (the maximum-softmax-probability
    baseline) beside its AUROC for the regression's errors."""
    lines = []
    for split, scores in uncertainty.items():
        e = scores.get("one_minus_max_p")
        if not e or "misclassification_auroc" not in e:
            continue
        rate = 100 * e["misclassification_rate"]
        own, regression = _score_interval(e, "misclassification_auroc"), _score_interval(e, "auroc")
        lines.append(
            f"- **{split}**: max p flags the classifier's own misclassifications ({rate:.0f}% of the frames) with "
            f"AUROC {own}, the regression's errors above one bin with AUROC {regression}."
        )
    return lines


def _overlaps(a: dict, b: dict) -> bool:
    ia, ib = a.get("auroc_ci95") or [a["auroc"]] * 2, b.get("auroc_ci95") or [b["auroc"]] * 2
    return ia[0] <= ib[1] and ib[0] <= ia[1]


def uncertainty_findings(uncertainty: dict) -> list[str]:
    """Per split: the best score by AUROC, and CARIL's best score against MC-dropout and the ensemble."""
    lines = []
    for split, scores in uncertainty.items():
        ranked = sorted((s for s in scores if scores[s]["auroc"] is not None), key=lambda s: -scores[s]["auroc"])
        if not ranked:
            lines.append(f"- **{split}**: no frame (or every frame) has an error above one bin; AUROC is undefined.")
            continue
        best = ranked[0]
        text = f"- **{split}**: the best error detector is {best} (AUROC {_score_interval(scores[best], 'auroc')})"
        caril = [s for s in ranked if s in CARIL_SCORES]
        if caril:
            own = caril[0]
            for name, score in BASELINE_SCORES:
                if score not in scores or scores[score]["auroc"] is None:
                    continue
                other = scores[score]
                if _overlaps(scores[own], other):
                    verdict = "the intervals overlap: no measurable difference"
                else:
                    verdict = "CARIL's is better" if scores[own]["auroc"] > other["auroc"] else f"{name} is better"
                text += (
                    f"; CARIL's best, {own} ({_score_interval(scores[own], 'auroc')}), against {name} "
                    f"({_score_interval(other, 'auroc')}): {verdict}"
                )
        lines.append(text + ".")
    return lines


def failure_table(prediction: dict) -> list[str]:
    lines = [
        "| condition | arm | score | AUROC, off the lane in 10 steps | 20 steps | flagged / departed | lead [s] |",
        "|---|---|---|---|---|---|---|",
    ]
    for condition, by_arm in prediction.items():
        for arm, scores in by_arm.items():
            for score, e in scores.items():
                lines.append(
                    f"| {condition} | {arm} | {score} | {number(e['auroc_k10'])} | {number(e['auroc_k20'])} | "
                    f"{e['flagged']}/{e['departures']} | {number(e['median_lead_s'])} |"
                )
    return lines


def handover_table(curves: dict) -> list[str]:
    """The area of each score's curve (where the results have one) and the per-rate entries."""
    lines = []
    summaries = {score: curve[SUMMARY] for score, curve in curves.items() if SUMMARY in curve}
    if summaries:
        lines += [
            "| score | area under departures vs expert share (lower is better) [95% CI over runs] | "
            "measured expert shares | area − random's [95% CI over runs] |",
            "|---|---|---|---|",
        ]
        for score, e in summaries.items():
            low, high = e["expert_share_range"]
            lines.append(
                f"| {score} | {interval(_area(e))} | {100 * low:.0f}% to {100 * high:.0f}% | "
                f"{interval(_difference(e.get('vs_random')))} |"
            )
        lines.append("")
    lines += [
        "| score | target rate | interventions / km | expert share of distance | s between hand-overs | departures |",
        "|---|---|---|---|---|---|",
    ]
    for score, by_rate in curves.items():
        for rate, e in rate_entries(by_rate).items():
            lines.append(
                f"| {score} | {rate} | {interval(e['interventions_per_km'])} | {interval(e['expert_share'], True)} | "
                f"{interval(e['time_between_interventions'])} | {rate_cell(e)} |"
            )
    return lines


def _area(summary: dict) -> dict:
    return {"mean": summary["area"], "ci95": summary["ci95"]}


def _difference(vs_random: dict | None) -> dict | None:
    return vs_random and {"mean": vs_random["difference"], "ci95": vs_random["ci95"]}


def area_finding(condition: str, curves: dict) -> str:
    """The score with the smallest area and whether its interval over runs excludes random's area."""
    summaries = {score: curve[SUMMARY] for score, curve in curves.items()}
    best = min(summaries, key=lambda score: summaries[score]["area"])
    e, reference = summaries[best], summaries.get(RANDOM_SCORE)
    line = (
        f"- **{condition}**: the smallest area under departures against expert share (anchored at the policy alone "
        f"and the expert alone; lower is better) is {best}'s, {interval(_area(e))}"
    )
    if best == RANDOM_SCORE:
        return line + ": no score hands over better than at random."
    if reference is None:
        return line + "."
    line += f"; random's is {interval(_area(reference))}"
    difference = _difference(e.get("vs_random"))
    if e["ci95"] is None:  # a shared arm (the ensemble): against each of random's runs instead
        if not difference or difference["ci95"] is None:
            return line + f": {best} is one policy for all runs, so its area has no interval over runs to compare."
        excludes = not difference["ci95"][0] <= 0.0 <= difference["ci95"][1]
        return line + (
            f": {best} is one policy for all runs (no interval of its own); against random's runs, {best} − random = "
            f"{interval(difference)}, which {'excludes' if excludes else 'does not exclude'} 0."
        )
    excludes = not e["ci95"][0] <= reference["area"] <= e["ci95"][1]
    verdict = "excludes" if excludes else "does not exclude"
    paired = f" (paired over runs, {best} − random = {interval(difference)})" if difference else ""
    return line + f": {best}'s interval {verdict} random's area{paired}."


def handover_findings(condition: str, curves: dict, paired: dict) -> list[str]:
    """Which score buys the most safety per intervention: the smallest area under the curve, and per score at
    how many rates it differs from the random hand-over at the same rate (results written before the areas:
    the mean departure rate over the target rates, and each pair against random)."""
    if not curves:
        return []
    against: dict[str, list[tuple[str, dict]]] = {}
    for key, pair in paired.items():
        a, _, b = key.partition("__vs__")
        if a.startswith("handover:") and b.startswith("handover:random:"):
            against.setdefault(a.split(":")[1], []).append((f"{a} vs {b}", pair))
    if all(SUMMARY in curve for curve in curves.values()):
        return [area_finding(condition, curves)] + [
            f"- {score} vs random at the same rate: a significant difference in departures (run-aware, adjusted) at "
            f"{sum(significant(pair) for _, pair in pairs)} of {len(pairs)} rates."
            for score, pairs in against.items()
        ]
    summary = {
        score: (
            float(np.mean([e["departure_rate"] for e in by_rate.values()])),
            float(np.mean([e["expert_share"]["mean"] or 0.0 for e in by_rate.values()])),
        )
        for score, by_rate in curves.items()
    }
    best = min(summary, key=lambda score: summary[score])
    lines = [
        f"- **{condition}**: over the target rates, the fewest departures come with {best} (mean departure rate "
        f"{100 * summary[best][0]:.0f}% with the expert driving {100 * summary[best][1]:.0f}% of the distance); "
        + "; ".join(f"{s}: {100 * d:.0f}% at {100 * e:.0f}%" for s, (d, e) in summary.items() if s != best)
        + "."
    ]
    for name, pair in (item for pairs in against.values() for item in pairs):
        verdict = "significant" if significant(pair) else "not significant"
        adjusted = pair.get("p_adjusted", pair["mcnemar_p"])
        lines.append(
            f"- {name}: rescued {pair['rescued']}, lost {pair['lost']} (McNemar p = {pair['mcnemar_p']:.3g}, "
            f"run-aware adjusted {adjusted:.3g}: {verdict})."
        )
    return lines


def _handover_section(results: dict, rel: dict) -> list[str]:
    condition = results["setup"].get("handover_condition")
    if not condition:
        return []
    curves = results["handover"]
    return [
        f"## Hand-over to the expert, condition `{condition}`",
        "",
        f"When a score exceeds its threshold (set so that a target rate of the validation frames would trigger), "
        f"the expert drives for at least {results['setup']['handover_hold_steps']} steps, then hands back to the "
        "regression arm (the ensemble for ensemble_std); `random` triggers at random at the same rates. The area "
        "under each score's curve (departure rate against the expert's share of the distance, over the target "
        "rates, from the policy alone at share 0 to the expert alone at 1) is a mean over training runs with a "
        "t interval over them; per rate, means with 95% bootstrap intervals (runs, then scenarios):",
        "",
        *handover_findings(condition, curves, results["conditions"][condition]["paired"]),
        "",
        *handover_table(curves),
        "",
        f"![handover]({rel['handover']})",
        "",
        *paired_table({condition: results["conditions"][condition]}, handover=True),
        "",
    ]


def write_report(results: dict, figures: dict[str, Path], path: Path) -> Path:
    """Markdown report: setup, findings, departures, paired tests, runs, shapes, Tables III-VI, figures."""
    setup, arms = results["setup"], list(results["arms"])
    conditions = results["conditions"]
    final, headline = setup["final_checkpoint"], setup["headline_condition"]
    rel = {key: figure.relative_to(path.parent).as_posix() for key, figure in figures.items()}
    world = setup["world"]
    driving = driving_arms(arms)
    lines = [
        "# CARIL closed-loop evaluation",
        "",
        f"Does the correction help, where, and how sure? Checkpoint `{final}` of {setup['n_training_runs']} training "
        "run(s); details, tables and figures below.",
        "",
        *summary(results),
        "",
        "## Departures per condition and arm",
        "",
        *departures_table(conditions, driving),
        "",
        f"![departures]({rel['departures']})",
        "",
        *axes_section(results, rel, driving),
        *explain_section(results, rel),
        "## Paired comparisons",
        "",
        "Every compared pair of arms that drive alone (hand-over arms: their own section), on the same (run, "
        "scenario) pairs: exact McNemar p on the discordant departures pooled over runs (descriptive), the "
        "run-aware p (t-test over training runs of the per-run difference) and that p adjusted within its family "
        f"(primary: {', '.join(' vs '.join(pair) for pair in PRIMARY_PAIRS)} on conditions outside an axis, "
        f"{CORRECTIONS[FAMILIES['primary']]}; secondary: every other pair, {CORRECTIONS[FAMILIES['secondary']]}), "
        "and the paired differences with two-level bootstrap intervals (runs, then scenarios).",
        "",
        *paired_table(conditions),
        "",
        "## Setup",
        "",
        f"{setup['n_training_runs']} training run(s) ({', '.join(setup['runs'])}), checkpoint(s) "
        f"{', '.join(setup['checkpoints'])} (`{final}` is reported unless named). World: {world['camera']} camera "
        f"{world['image_size'][0]}x{world['image_size'][1]}, {world['speed']:g} m/s, spawn offset up to "
        f"{world['initial_offset']:g} m. Arms: " + "; ".join(f"**{n}**: {d}" for n, d in results["arms"].items()) + ". "
        "Conditions: " + "; ".join(f"**{n}**: {d}" for n, d in setup["conditions"].items()) + ". "
        f"Each condition draws {setup['scenarios_per_condition']} independent scenarios from its suite (the paper "
        f"suite: {setup['paper_suite']['trials_per_route']} trials per route of {setup['paper_suite']['town']}); "
        "every arm and run drives the same scenarios with the same spawn and disturbance.",
        "",
        "Statistics: departure rates with 95% Wilson intervals; means with 95% bootstrap intervals that resample "
        "training runs, then scenarios; arms compared on the same (run, scenario) pairs by a t-test over training "
        "runs of the per-run difference in departure rate (runs are the units: runs that disagree make it wide), "
        "adjusted for multiplicity within its family, with bootstrap intervals of the paired differences. The "
        "pooled exact McNemar p is shown for reference: it treats the pairs within a run as independent although "
        "they share a model.",
        "",
        "## Per training run",
        "",
        *runs_table(conditions, driving),
        "",
        "## Completion, tracking and route similarity with intervals",
        "",
        "Runs that leave the lane end early and are compared, partial, with the whole reference; the *completed* "
        "column keeps only runs that reached the goal on the lane. The random spawn offset makes the start "
        "dominate Fréchet for good drivers (it is at least the offset).",
        "",
        *shape_table(conditions, arms),
        "",
        "## Is the confidence any good?",
        "",
        "Calibration of the classification head (ECE over 15 confidence bins, NLL, multiclass Brier), before "
        "and after temperature scaling fitted on the validation set; mean over training runs:",
        "",
        *calibration_table(results["calibration"]),
        "",
        "Error detection: how well each score (higher = less confident) flags frames whose regression error "
        "exceeds one bin width; AUROC / AUPRC / AURC (area under the risk-coverage curve, mean absolute error "
        "of the kept frames; lower is better) with a 95% Student-t interval over training runs (the ensemble "
        "is one model: no interval).",
        "",
        *uncertainty_findings(results["uncertainty"]),
        "",
        "The fair test of max p (Hendrycks & Gimpel's maximum-softmax-probability baseline): how well it flags "
        "the frames the classifier itself gets wrong (most probable bin != label), beside how well it flags the "
        "regression's errors (the errors Algorithm 1 uses it for):",
        "",
        *msp_findings(results["uncertainty"]),
        "",
        *uncertainty_table(results["uncertainty"]),
        "",
        *[f"![{key}]({rel[key]})" for key in ("reliability", "risk_coverage", "auroc")],
        "",
        "Does low confidence come before trouble? Per step of every trial: AUROC of the score for the car "
        "leaving the lane within the next k steps, and the median time between the first step whose score "
        "exceeds its threshold (its 90th percentile on the validation set) and the departure:",
        "",
        *failure_table(results["failure_prediction"]),
        "",
        *_handover_section(results, rel),
        f"## Classification head on the test split, `{final}` of {next(iter(setup['runs']))} (paper Table III)",
        "",
        *_classification(results["classification"]),
        "",
        spread_line(results["classification_spread"]),
        "",
        f"![confusion matrix]({rel['confusion_matrix']})",
        "",
        *_paper_section(conditions, headline, arms, setup["n_points"]),
        "",
        "## Scenarios",
        "",
        *distributions_table(setup["distributions"]),
        "",
        f"![scenarios]({rel['scenarios']})",
        "",
        "## Figures (first training run)",
        "",
    ]
    for key, link in rel.items():
        shown = ("confusion_matrix", "departures", "scenarios", "reliability", "risk_coverage", "auroc", "handover")
        if key not in shown:
            lines += [f"![{key}]({link})", ""]
    lines += ["All numbers: `results.json`; one row per trial: `trials.csv`; per-step logs: `trials/`.", ""]
    path.write_text("\n".join(lines))
    return path
