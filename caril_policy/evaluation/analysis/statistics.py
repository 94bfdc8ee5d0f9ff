"""Intervals and paired tests of the experiment.

* Rates (departures, completion as a share): 95% Wilson score interval (``scipy.stats.binomtest``).
* Means of a metric over training runs x scenarios: a two-level (hierarchical) percentile bootstrap
  that resamples training runs, then scenarios within each drawn run, so the interval carries both
  the spread between training seeds and between scenarios. scipy's ``bootstrap`` resamples one level
  only, hence the few lines here; the resampling generator is seeded, so intervals are reproducible.
* Paired departures of two arms on the same (run, scenario) pairs: the pooled exact McNemar test (a
  two-sided binomial test of the discordant pairs, ``scipy.stats.binomtest``) is descriptive only: it
  treats the pairs as independent, although pairs within one training run share a model. The test behind
  the word *significant* is run-aware (:func:`run_aware_p`): runs are the units (clusters), so it widens
  when the training runs disagree. The paired difference in departure rate gets the two-level bootstrap
  interval.
* Multiplicity: the primary comparisons (:data:`PRIMARY_PAIRS`, named before any run) on each shift axis'
  summary and on each condition that is no axis level are one family with Holm's correction; every other
  pair (the primary pairs at single levels included) a second family with Benjamini-Hochberg's
  (``statsmodels.stats.multitest.multipletests``).
"""

import math
import warnings

import numpy as np
import pandas as pd
from scipy import stats
from statsmodels.stats.multitest import multipletests

from caril_policy.evaluation.closed_loop.arm_names import IMPROVED

CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 20260101
# The comparisons the experiment is for, named before it runs: the correction against the regression it
# corrects (paper), against the classification head alone, and the improved correction (caril_improved: the rule
# beyond Algorithm 1 chosen on the tune stream before the evaluation, analysis.improved_choice) against both. The
# candidates themselves (caril_disagreement, caril_blend, caril_learned_gate) are secondary: naming all three
# primary would spend the family's power on candidates. Every other pair is secondary; the oracle gate is an upper
# bound.
PRIMARY_PAIRS = (
    ("caril", "regression"),
    ("caril", "classification_only"),
    (IMPROVED, "caril"),
    (IMPROVED, "classification_only"),
)
ALPHA = 0.05  # "significant": the adjusted p below it
FAMILIES = {"primary": "holm", "secondary": "fdr_bh"}  # statsmodels' multipletests methods
CORRECTIONS = {"holm": "Holm", "fdr_bh": "Benjamini-Hochberg"}


def wilson_interval(successes: int, trials: int, confidence: float = CONFIDENCE) -> list[float] | None:
    """[low, high] of the Wilson score interval for a proportion; ``None`` without trials."""
    if trials == 0:
        return None
    interval = stats.binomtest(int(successes), int(trials)).proportion_ci(confidence, method="wilson")
    return [float(interval.low), float(interval.high)]


def exact_mcnemar(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value from the discordant pair counts (1.0 when there are none)."""
    if only_a + only_b == 0:
        return 1.0
    return float(stats.binomtest(int(only_a), int(only_a + only_b), 0.5).pvalue)


def hierarchical_bootstrap(
    values: pd.DataFrame,
    column: str,
    *,
    run: str = "run",
    unit: str = "scenario",
    resamples: int = BOOTSTRAP_RESAMPLES,
    confidence: float = CONFIDENCE,
    seed: int = BOOTSTRAP_SEED,
) -> dict:
    """Mean of ``values[column]`` and its percentile interval, resampling runs then units within runs.

    NaN values (e.g. a shape metric of a run that did not complete) are left out of every mean. With
    one run only the units are resampled. Returns ``{"mean", "ci95"}`` (``None`` for no data).
    """
    table = values.pivot_table(index=run, columns=unit, values=column, aggfunc="first", dropna=False)
    matrix = table.to_numpy(dtype=np.float64)
    if matrix.size == 0 or np.isnan(matrix).all():
        return {"mean": None, "ci95": None}
    mean = float(np.nanmean(matrix))
    runs, units = matrix.shape
    rng = np.random.default_rng(seed)
    run_draw = rng.integers(0, runs, size=(resamples, runs)) if runs > 1 else np.zeros((resamples, 1), dtype=int)
    unit_draw = rng.integers(0, units, size=(resamples, runs, units))
    samples = matrix[run_draw[:, :, None], unit_draw]
    with warnings.catch_warnings():  # a resample may draw only NaN values: "Mean of empty slice"
        warnings.simplefilter("ignore", RuntimeWarning)
        means = np.nanmean(samples.reshape(resamples, -1), axis=1)
    means = means[np.isfinite(means)]
    alpha = (1 - confidence) / 2
    low, high = np.quantile(means, [alpha, 1 - alpha]) if means.size else (math.nan, math.nan)
    return {"mean": mean, "ci95": [float(low), float(high)]}


def paired_departures(a: pd.Series, b: pd.Series) -> dict:
    """Paired outcomes of arm a against arm b (boolean departures on the same index): ``rescued`` (b
    departed, a did not), ``lost`` (a departed, b did not), the concordant counts and McNemar's p."""
    a, b = a.astype(bool), b.astype(bool)
    rescued, lost = int((b & ~a).sum()), int((a & ~b).sum())
    return {
        "n_pairs": len(a),
        "rescued": rescued,
        "lost": lost,
        "both_departed": int((a & b).sum()),
        "neither_departed": int((~a & ~b).sum()),
        "mcnemar_p": exact_mcnemar(rescued, lost),
    }


def run_aware_p(differences, n_units: int) -> float | None:
    """Two-sided p of a Student t-test over training runs of the per-run paired difference in departure rate
    (a cluster-level analysis: the runs are the units of replication, so runs that disagree give a large p
    however many scenarios agree). ``None`` with fewer than two runs. When every run shows exactly the same
    difference, the spread is taken as ``1 / n_units`` (one scenario's worth of one run), so the exact
    agreement of a few runs is a finite result, not p = 0."""
    values = np.asarray([v for v in differences if v is not None and np.isfinite(v)], dtype=float)
    if len(values) < 2:
        return None
    if np.ptp(values) == 0:
        if values[0] == 0:
            return 1.0
        t = abs(values[0]) / (1.0 / max(n_units, 1) / math.sqrt(len(values)))
        return float(2 * stats.t.sf(t, len(values) - 1))
    return float(stats.ttest_1samp(values, 0.0).pvalue)


def tested_p(pair: dict) -> float:
    """The p-value behind a pair's verdict: the run-aware one, or McNemar's where one run only (or results
    written before the run-aware test)."""
    p = pair.get("run_p")
    return pair["mcnemar_p"] if p is None else p


def t_interval(values: list[float], confidence: float = CONFIDENCE) -> list[float] | None:
    """Student-t interval of the mean of a few values (training runs); ``None`` for fewer than two."""
    values = np.asarray([v for v in values if v is not None], dtype=float)
    if len(values) < 2:
        return None
    if values.std() == 0:
        return [float(values.mean())] * 2
    low, high = stats.t.interval(confidence, len(values) - 1, loc=values.mean(), scale=stats.sem(values))
    return [float(low), float(high)]


def significant(pair: dict) -> bool:
    """The words' rule: the run-aware p adjusted within its family (McNemar's, in results without one) is below
    :data:`ALPHA`."""
    return pair.get("p_adjusted", pair.get("mcnemar_p")) < ALPHA


def is_primary(a: str, b: str) -> bool:
    """Whether the pair is named in :data:`PRIMARY_PAIRS` (either order)."""
    return (a, b) in PRIMARY_PAIRS or (b, a) in PRIMARY_PAIRS


def primary_key(key: str) -> str:
    """A primary pair's ``a__vs__b`` key in the order :data:`PRIMARY_PAIRS` names it (a condition's pairs follow
    the order of the arms given)."""
    a, b = key.split("__vs__")
    return key if (a, b) in PRIMARY_PAIRS else f"{b}__vs__{a}"


def adjust_family(members: list[dict], family_name: str) -> None:
    """Add ``family`` and ``p_adjusted`` to each pair of one family (each with ``p_value`` and ``tested``):
    the family's correction (:data:`FAMILIES`) over the tested pairs, 1 for the untested."""
    for member in members:
        member["family"] = family_name
        member["p_adjusted"] = 1.0  # untested: no test, nothing to adjust
    tested = [m for m in members if m["tested"]]
    if tested:
        adjusted = multipletests([m["p_value"] for m in tested], method=FAMILIES[family_name])[1]
        for member, p in zip(tested, adjusted, strict=True):
            member["p_adjusted"] = float(p)


def adjust_pairs(conditions: dict, primary: dict, axis_levels: set[str]) -> dict:
    """Add ``family`` and ``p_adjusted`` to every ``a__vs__b`` pair of every condition and to every entry of
    ``primary`` (``a__vs__b -> axis -> test``, from the axes' summaries), and add the primary pairs of each
    condition that is no axis level (``axis_levels``: the names of those that are) to ``primary``: Holm over
    the primary family, Benjamini-Hochberg over the secondary one. A pair without discordant outcomes is no
    test (p = 1 whatever the data): it stays out of its family, with p_adjusted 1."""
    families: dict[str, list[dict]] = {name: [] for name in FAMILIES}
    reversed_pairs = set()  # (primary key, condition) of the pairs a condition holds as b__vs__a
    for name, condition in conditions.items():
        for key, pair in condition["paired"].items():
            if "__vs__" not in key:
                continue
            tested = bool(pair["rescued"] + pair["lost"])
            pair.update(p_value=tested_p(pair), tested=tested)
            if is_primary(*key.split("__vs__")) and name not in axis_levels:
                primary.setdefault(primary_key(key), {})[name] = pair
                if primary_key(key) != key:
                    reversed_pairs.add((primary_key(key), name))
                continue
            families["secondary"].append(pair)
    families["primary"] = [test for tests in primary.values() for test in tests.values()]
    for name, members in families.items():
        adjust_family(members, name)
    for key, tests in primary.items():
        for name, test in tests.items():
            if name in conditions:  # the condition's pair itself, seen as a primary test
                tests[name] = primary_view(test, flip=(key, name) in reversed_pairs)
    return conditions


def primary_view(pair: dict, flip: bool = False) -> dict:
    """A condition's pair in the shape of an axis' primary test (``flip``: the pair is b - a, the test a - b)."""
    difference, sign = pair["departure_difference"], -1.0 if flip else 1.0
    interval = difference["ci95"] and sorted(sign * bound for bound in difference["ci95"])
    keys = ("p_value", "p_adjusted", "family", "tested", "n_training_runs")
    view = {"difference": None if difference["mean"] is None else sign * difference["mean"], "ci95": interval}
    view["run_differences"] = {run: sign * d for run, d in pair.get("run_differences", {}).items()}
    return view | {k: pair.get(k) for k in keys}
