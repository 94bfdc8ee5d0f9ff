"""Uncertainty scores and their quality metrics against hand-computed values on tiny inputs."""

import numpy as np
import pandas as pd
import pytest
import torch

from caril_policy.evaluation.offline.uncertainty_quality import (
    calibration,
    detection,
    failure_prediction,
    risk_coverage,
)
from caril_policy.uncertainty import fit_temperature, mc_dropout
from tests.synthetic import pilotnet_policy


def test_risk_coverage_and_aurc_by_hand():
    score, error = np.array([0.1, 0.4, 0.2, 0.3]), np.array([1.0, 4.0, 2.0, 3.0])
    curve, aurc = risk_coverage(score, error)
    # kept most confident first: errors 1, 2, 3, 4 -> running means 1, 1.5, 2, 2.5
    assert aurc == pytest.approx(1.75)
    assert curve[0] == 1.0 and curve[-1] == pytest.approx(2.5) and len(curve) == 21
    assert curve[10] == pytest.approx(1.5)  # 50% coverage: the two most confident frames


def test_detection_auroc_and_auprc():
    score, error = np.array([0.1, 0.4, 0.2, 0.3]), np.array([1.0, 4.0, 2.0, 3.0])
    perfect = detection({"s": score}, error, bin_width=2.5)["s"]
    assert perfect["auroc"] == 1.0 and perfect["auprc"] == 1.0 and perfect["error_rate"] == 0.5
    inverted = detection({"s": -score}, error, bin_width=2.5)["s"]
    assert inverted["auroc"] == 0.0
    # one positive ranked first, one below a negative: AUROC 3/4; AP = (1 + 2/3) / 2
    mixed = detection({"s": np.array([0.9, 0.5, 0.6, 0.1])}, np.array([3.0, 3.0, 0.0, 0.0]), bin_width=1.0)["s"]
    assert mixed["auroc"] == pytest.approx(0.75) and mixed["auprc"] == pytest.approx((1 + 2 / 3) / 2)
    assert detection({"s": score}, error, bin_width=10.0)["s"]["auroc"] is None  # no error at all


def test_calibration_metrics_by_hand():
    probs = np.array([[0.9, 0.1], [0.9, 0.1], [0.62, 0.38], [0.62, 0.38]])
    labels = np.array([0, 1, 0, 0])
    result = calibration(np.log(probs), labels)
    # top-label bins: conf 0.9 (accuracy 1/2), conf 0.62 (accuracy 1): (0.4 * 2 + 0.38 * 2) / 4
    assert result["ece"] == pytest.approx(0.39, abs=1e-6)
    assert result["nll"] == pytest.approx(-np.mean(np.log([0.9, 0.1, 0.62, 0.62])))
    assert result["brier"] == pytest.approx((0.02 + 1.62 + 2 * (0.38**2 + 0.38**2)) / 4)
    assert result["reliability"]["accuracy"] == pytest.approx([1.0, 0.5])


def test_temperature_scaling_lowers_nll_of_an_overconfident_head():
    rng = np.random.default_rng(0)
    true_logits = 2.0 * rng.standard_normal((4000, 11))
    probs = torch.as_tensor(true_logits).softmax(dim=1).numpy()
    labels = np.array([rng.choice(11, p=p) for p in probs])
    overconfident = 4.0 * true_logits
    temperature = fit_temperature(overconfident, labels)
    assert temperature == pytest.approx(4.0, rel=0.1)
    before, after = calibration(overconfident, labels), calibration(overconfident, labels, temperature)
    assert after["nll"] < before["nll"] - 0.5 and after["ece"] < before["ece"] / 3


def test_mc_dropout_rows_draw_from_their_own_streams():
    torch.manual_seed(0)
    policy, _, _ = pilotnet_policy()
    policy.eval()
    images = torch.rand(5, 3, 64, 64)

    def generators(seeds):
        return [torch.Generator().manual_seed(s) for s in seeds]

    regressions, probs = mc_dropout(policy.model, images, 10, generators(range(5)))
    assert regressions.shape == (10, 5) and probs.shape == (10, 5, 11)
    assert (regressions.std(dim=0) > 0).all()  # dropout is on: the passes differ
    alone, _ = mc_dropout(policy.model, images[2:3], 10, generators([2]))
    assert torch.allclose(alone[:, 0], regressions[:, 2], atol=1e-6)
    assert policy.model.trunk[2].training is False  # the network's own modules stay in eval mode
    with torch.no_grad():
        plain = policy.model(images)[0]
    assert not torch.allclose(regressions.mean(dim=0), plain)


def test_failure_prediction_from_a_score_that_rises_before_the_departure():
    rows = []
    for scenario, departs in (("a", True), ("b", False)):
        for step in range(30):
            left = 30 - step if departs else np.inf
            rows.append(
                {"run": "r", "condition": "c", "arm": "x", "scenario": scenario, "step": step, "fps": 10}
                | {"steps_to_departure": left, "entropy": step / 30 if departs else 0.1}
            )
    result = failure_prediction(pd.DataFrame(rows), {"r": {"entropy": 0.5}})["c"]["x"]["entropy"]
    assert result["auroc_k10"] == 1.0 and result["auroc_k20"] == 1.0
    assert result["departures"] == 1 and result["flagged"] == 1
    assert result["median_lead_s"] == pytest.approx(1.4)  # first step above 0.5 is step 16: 14 steps left
