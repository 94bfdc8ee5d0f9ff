"""Intervals and tests against values computed by hand or known from the literature."""

import numpy as np
import pandas as pd
import pytest

from caril_policy.evaluation.analysis.statistics import (
    exact_mcnemar,
    hierarchical_bootstrap,
    paired_departures,
    wilson_interval,
)


def test_wilson_interval_matches_the_closed_form():
    # Wilson (1927): centre (k + z^2/2) / (n + z^2), half-width z / (n + z^2) * sqrt(k (n - k) / n + z^2 / 4)
    k, n, z = 7, 30, 1.959963984540054
    centre = (k + z**2 / 2) / (n + z**2)
    half = z / (n + z**2) * np.sqrt(k * (n - k) / n + z**2 / 4)
    assert wilson_interval(k, n) == pytest.approx([centre - half, centre + half], abs=1e-9)
    low, high = wilson_interval(0, 30)
    assert low == pytest.approx(0.0, abs=1e-12) and high == pytest.approx(0.1135, abs=1e-4)
    assert wilson_interval(0, 0) is None


def test_exact_mcnemar_is_the_two_sided_binomial_of_the_discordant_pairs():
    assert exact_mcnemar(0, 0) == 1.0
    assert exact_mcnemar(5, 0) == pytest.approx(2 * 0.5**5)  # 0.0625: not significant at 0.05
    assert exact_mcnemar(6, 0) == pytest.approx(2 * 0.5**6)
    assert exact_mcnemar(3, 3) == pytest.approx(1.0)
    assert exact_mcnemar(1, 9) == pytest.approx(exact_mcnemar(9, 1))


def test_paired_departures_counts_rescued_and_lost():
    a = pd.Series([0, 0, 1, 0, 1])
    b = pd.Series([1, 1, 1, 0, 0])
    result = paired_departures(a, b)
    assert (result["rescued"], result["lost"], result["both_departed"], result["neither_departed"]) == (2, 1, 1, 1)
    assert result["mcnemar_p"] == pytest.approx(1.0)


def _frame(matrix):
    return pd.DataFrame(
        [{"run": r, "scenario": s, "v": value} for r, row in enumerate(matrix) for s, value in enumerate(row)]
    )


def test_hierarchical_bootstrap_mean_interval_and_determinism():
    rng = np.random.default_rng(0)
    values = _frame(rng.normal(1.0, 0.1, size=(3, 40)))
    first = hierarchical_bootstrap(values, "v")
    assert first == hierarchical_bootstrap(values, "v")  # seeded: reproducible
    assert first["mean"] == pytest.approx(values["v"].mean())
    low, high = first["ci95"]
    assert low < first["mean"] < high and high - low < 0.1
    constant = hierarchical_bootstrap(_frame(np.full((2, 5), 3.0)), "v")
    assert constant == {"mean": 3.0, "ci95": [3.0, 3.0]}


def test_hierarchical_bootstrap_widens_with_the_spread_between_runs():
    scenarios = np.random.default_rng(1).normal(0.0, 0.1, size=40)
    same = hierarchical_bootstrap(_frame([scenarios, scenarios, scenarios]), "v")
    spread = hierarchical_bootstrap(_frame([scenarios - 1, scenarios, scenarios + 1]), "v")
    width = lambda r: r["ci95"][1] - r["ci95"][0]  # noqa: E731
    assert width(spread) > 5 * width(same)


def test_hierarchical_bootstrap_leaves_nan_out_and_handles_no_data():
    values = _frame([[1.0, np.nan, 3.0], [np.nan, np.nan, 5.0]])
    assert hierarchical_bootstrap(values, "v")["mean"] == pytest.approx(3.0)
    assert hierarchical_bootstrap(_frame([[np.nan, np.nan]]), "v") == {"mean": None, "ci95": None}
