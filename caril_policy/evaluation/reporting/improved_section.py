"""The report's lines about the improved correction: which rule it is and how the tune stream chose it, and
whether it beats both heads by the primary run-aware tests (with the oracle gate's rates: the room there was)."""

from caril_policy.evaluation.analysis.statistics import significant
from caril_policy.evaluation.closed_loop.arm_names import IMPROVED, ORACLE
from caril_policy.evaluation.closed_loop.conditions import NOMINAL
from caril_policy.evaluation.reporting.cells import departure_rate

HEADS = ("caril", "classification_only")


def _how(choice: dict) -> str:
    table = "; ".join(
        f"{arm} departed in {round(c['departure_rate'] * c['n_trials'])} of {c['n_trials']} trials "
        f"({100 * c['departure_rate']:.1f}%; mean |action − expert| {c['mean_abs_action_error']:.3f})"
        for arm, c in choice["candidates"].items()
    )
    return (
        f"chosen on the tune stream ({choice['n_training_runs']} run(s) x {choice['scenarios_per_condition']} "
        f"scenarios per condition of {', '.join(choice['conditions'])}; no evaluation scenario) by {choice['rule']}: "
        f"{table}"
    )


def _verdict(results: dict) -> str:
    tests = [results.get("primary", {}).get(f"{IMPROVED}__vs__{head}") for head in HEADS]
    if not all(tests):
        return f"not compared with both heads ({' and '.join(HEADS)} must both drive)"
    first, second = tests
    conditions = results["conditions"]
    shifted = [  # the axes and the shifted conditions: neither level 0 nor the paper's fixed routes
        name
        for name in first
        if name != NOMINAL and name in second and conditions.get(name, {}).get("suite") != "paper"
    ]
    beats = [
        name
        for name in shifted
        if all(t[name]["tested"] and significant(t[name]) and t[name]["difference"] < 0 for t in tests)
    ]
    said = (
        f"**yes** on {', '.join(beats)} (it departs significantly less than both there)"
        if beats
        else f"**no**: on none of {', '.join(shifted) or 'the shifted conditions'} does it depart significantly "
        "less than both (each difference is in the primary lines above)"
    )
    worse = [
        head
        for head, t in zip(HEADS, tests, strict=True)
        if NOMINAL in t and t[NOMINAL]["tested"] and significant(t[NOMINAL]) and t[NOMINAL]["difference"] > 0
    ]
    if NOMINAL in first:
        said += (
            f"; at level 0 ({NOMINAL}) it departs significantly more than {' and '.join(worse)}"
            if worse
            else f"; at level 0 ({NOMINAL}) no more than either (no significant excess)"
        )
    if ORACLE in results["arms"]:
        rates = {name: [departure_rate(results, name, arm) for arm in (ORACLE, IMPROVED)] for name in shifted}
        room = [
            f"{name} {100 * oracle:.0f}% (vs {100 * improved:.0f}%)"
            for name, (oracle, improved) in rates.items()
            if oracle is not None and improved is not None
        ]
        said += f". The oracle gate (the head closer to the expert: an upper bound) departs {'; '.join(room)}"
    return said


def improved_lines(results: dict) -> list[str]:
    """One or two summary lines: the choice (a tune run) or the chosen arm and its verdict (an evaluation)."""
    choice = results.get("improved_correction")
    if not choice:
        return []
    if results["setup"].get("scenario_stream") == "tune":
        return [f"- **Improved correction**: this tune run chooses **{choice['chosen']}**, {_how(choice)}."]
    return [
        f"- **{IMPROVED}** is **{choice['chosen']}**, {_how(choice)}; chosen before this evaluation "
        f"(`{choice['tune_results']}`).",
        f"- **Does the improved correction beat both heads** (primary, run-aware)? {_verdict(results)}.",
    ]
