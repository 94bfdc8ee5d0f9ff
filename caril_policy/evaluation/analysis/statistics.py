"""Intervals and paired tests of the experiment.

* Rates (departures, completion as a share): 95% Wilson score interval (``scipy.stats.binomtest``).
* Means of a metric over training runs x scenarios: a two-level (hierarchical) percentile bootstrap
  that resamples training runs, then scenarios within each drawn run, so the interval carries both
  the spread between training seeds and between scenarios. scipy's ``bootstrap`` resamples one level
  only, hence the few lines here; the resampling generator is seeded, so intervals are reproducible.
* Paired departures of two arms on the same (run, scenario) pairs: exact McNemar test, i.e. a
  two-sided binomial test of the discordant pairs (``scipy.stats.binomtest``). Pairs within one
  training run share a model, so the test treats them as independent; the per-run table shows the
  spread between runs, and the paired difference in departure rate gets the two-level bootstrap
  interval, which does not.
* Multiplicity: the primary comparisons (named in :data:`PRIMARY_PAIRS` before any run) are one
  family with Holm's correction, every other pair a second family with Benjamini-Hochberg's
  (``statsmodels.stats.multitest.multipletests``).
"""

import math
import warnings

import numpy as np
import pandas as pd
from scipy import stats
from statsmodels.stats.multitest import multipletests

CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 20260101
# The comparisons the experiment is for, named before it runs: the correction against the regression it
# corrects (paper), and against the classification head alone. Every other pair is secondary.
PRIMARY_PAIRS = (("caril", "regression"), ("caril", "classification_only"))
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


def t_interval(values: list[float], confidence: float = CONFIDENCE) -> list[float] | None:
    """Student-t interval of the mean of a few values (training runs); ``None`` for fewer than two."""
    values = np.asarray([v for v in values if v is not None], dtype=float)
    if len(values) < 2:
        return None
    if values.std() == 0:
        return [float(values.mean())] * 2
    low, high = stats.t.interval(confidence, len(values) - 1, loc=values.mean(), scale=stats.sem(values))
    return [float(low), float(high)]


def family(a: str, b: str) -> str:
    """``primary`` for a pair named in :data:`PRIMARY_PAIRS` (either order), else ``secondary``."""
    return "primary" if (a, b) in PRIMARY_PAIRS or (b, a) in PRIMARY_PAIRS else "secondary"


def adjust_pairs(conditions: dict) -> dict:
    """Add ``family`` and ``p_adjusted`` to every ``a__vs__b`` pair of every condition: Holm over the
    primary family, Benjamini-Hochberg over the secondary one (each over all conditions together). A pair
    without discordant outcomes is no test (p = 1 whatever the data): it stays out of its family."""
    members = {name: [] for name in FAMILIES}
    for condition in conditions.values():
        for key, pair in condition["paired"].items():
            if "__vs__" in key:
                pair["family"], pair["p_adjusted"] = family(*key.split("__vs__")), 1.0
                if pair["rescued"] + pair["lost"]:
                    members[pair["family"]].append(pair)
    for name, group in members.items():
        if group:
            adjusted = multipletests([pair["mcnemar_p"] for pair in group], method=FAMILIES[name])[1]
            for pair, p in zip(group, adjusted, strict=True):
                pair["p_adjusted"] = float(p)
    return conditions
