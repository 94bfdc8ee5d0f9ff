"""The explanation of the heads' errors, from per-step logs: known numbers in, the same numbers out, under the
axis levels and conditions they belong to, and in the report's sentences, table and figure."""

import numpy as np
import pandas as pd
import pytest

from caril_policy.evaluation.analysis.explain import explain
from caril_policy.evaluation.closed_loop.conditions import AXES, CONDITIONS
from caril_policy.evaluation.offline.uncertainty_quality import misclassification_detection, offline_quality
from caril_policy.evaluation.reporting.explain_section import explain_section, plot_explain
from caril_policy.evaluation.reporting.report import msp_findings

SCALE = 4.0  # the limit is |expert| >= 0.25 action units


def _steps(condition: str, arm: str, cases: list[int], expert: list[float], regression: float, classes: float):
    """Steps whose regression / class errors are constant, the action error the regression's."""
    n = len(cases)
    return pd.DataFrame(
        {
            "condition": condition,
            "arm": arm,
            "run": "r1",
            "case": np.array(cases, dtype=float),
            "expert_steering": expert,
            "regression_error": [regression] * n,
            "class_error": [classes] * n,
            "action_error": [regression] * n,
        }
    )


@pytest.fixture(scope="module")
def explained() -> dict:
    level = AXES["curvature"].condition(3)
    steps = pd.concat(
        [
            _steps("nominal", "caril", [1, 1, 3, 4], [0.0, 0.1, 0.3, -0.25], regression=0.1, classes=-0.05),
            _steps(level.name, "caril", [2, 4, 4, 4], [0.3, 0.3, 0.0, 0.0], regression=-0.4, classes=0.2),
            _steps(level.name, "classification_only", [4, 4], [0.0, 0.0], regression=0.5, classes=0.1),
            _steps("held_out", "classification_only", [3, 3], [0.0, 0.5], regression=0.3, classes=0.2),
        ],
        ignore_index=True,
    )
    conditions = [CONDITIONS["nominal"], level, CONDITIONS["held_out"]]
    return explain(steps, conditions, ["caril", "classification_only"], SCALE)


def test_each_head_and_arm_error_case_share_and_saturation_per_level(explained):
    nominal, shifted = explained["curvature"]["0"], explained["curvature"]["3"]
    assert nominal["states_of"] == "caril" and nominal["regression_head"] == {"mean_abs_error": 0.1, "n_steps": 4}
    assert nominal["class_head"]["mean_abs_error"] == pytest.approx(0.05)
    assert [nominal["cases"][k]["share"] for k in "1234"] == [0.5, 0.0, 0.25, 0.25]
    assert nominal["saturation"]["share"] == 0.5 and nominal["saturation"]["limit_action_units"] == 0.25
    assert shifted["regression_head"]["mean_abs_error"] == pytest.approx(0.4)  # caril's states, not the other arm's
    assert shifted["classification_only"] == {"mean_abs_error": 0.5, "n_steps": 2}  # its own states
    assert shifted["cases"]["4"]["share"] == 0.75 and shifted["cases"]["4"]["class_head"][
        "mean_abs_error"
    ] == pytest.approx(0.2)
    assert "classification_only" not in nominal  # it did not drive there


def test_conditions_outside_an_axis_stand_alone_and_fall_back_to_an_arm_that_logs_both_heads(explained):
    assert set(explained) == {"curvature", "held_out"}
    held_out = explained["held_out"]
    assert held_out["states_of"] == "classification_only" and held_out["class_head"]["mean_abs_error"] == pytest.approx(
        0.2
    )
    assert held_out["saturation"]["share"] == 0.5


def test_the_report_says_the_numbers_and_shows_the_figure(explained, tmp_path):
    figure = plot_explain(explained, tmp_path / "explain.png")
    assert figure.stat().st_size > 0
    lines = explain_section({"explain": explained}, {"explain": "figures/explain.png"})
    text = "\n".join(lines)
    assert "- **curvature**" in text and "from level 0 to level 3 is 0.100 -> 0.400" in text
    assert "on 100% of the steps at level 3" not in text and "on 75% of the steps at level 3" in text  # cases 1,3,4
    assert "| curvature 3 | caril | 0.400 | 0.200 | 0.400 | 0.500 | 0% / 25% / 0% / 75% | 50% |" in text
    assert "![explain](figures/explain.png)" in text
    assert explain_section({}, {}) == []


def _frames(n: int = 40) -> dict:
    """Frames whose classifier is wrong on the first quarter, where max p is lowest; the regression's errors
    are elsewhere (the last quarter), where max p is high."""
    rng = np.random.default_rng(0)
    label = rng.integers(0, 11, n)
    logits = np.full((n, 11), -1.0)
    wrong = np.arange(n) < n // 4
    logits[np.arange(n), np.where(wrong, (label + 3) % 11, label)] = np.where(wrong, 0.5, 4.0)
    target = np.zeros(n)
    regression = np.where(np.arange(n) >= 3 * n // 4, 1.0, 0.0)
    probs = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    entropy = -(probs * np.log(probs + 1e-8)).sum(axis=1)
    return {
        "label": label,
        "logits": logits,
        "target": target,
        "regression": regression,
        "one_minus_max_p": 1 - probs.max(axis=1),
        "entropy": entropy,
    }


def test_max_p_is_judged_on_the_classifiers_own_mistakes_beside_the_regressions():
    frames = _frames()
    assert misclassification_detection(frames)["one_minus_max_p"] == {"auroc": 1.0, "rate": 0.25}
    quality = offline_quality({"r1": {"test": frames}, "r2": {"test": frames}}, None, bin_width=2 / 11)
    msp = quality["uncertainty"]["test"]["one_minus_max_p"]
    assert msp["misclassification_auroc"] == 1.0 and msp["misclassification_auroc_ci95"] == [1.0, 1.0]
    assert msp["auroc"] < 0.5  # the regression errs where the classifier is sure: max p cannot see it
    (line,) = msp_findings(quality["uncertainty"])
    assert "misclassifications (25% of the frames) with AUROC 1.00" in line
