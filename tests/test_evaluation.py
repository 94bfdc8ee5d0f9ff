"""Closed-loop trials, route metrics and their summaries, on the real env with a small real policy."""

import numpy as np
import pandas as pd
import pytest
import torch

from caril_policy.evaluation.experiment import DRIVING_METRICS, MODES, paired_outcomes, summarize, trial_metrics
from caril_policy.evaluation.rollout import run_trials
from caril_policy.evaluation.route_metrics import (
    SHAPE_METRICS,
    resample_by_arc_length,
    route_similarity,
    trim_at_goal,
)
from caril_policy.sim import CarilDrivingEnv
from tests.synthetic import pilotnet_policy


def quarter_circle(radius: float = 30.0, n: int = 400) -> np.ndarray:
    angle = np.linspace(0, np.pi / 2, n)
    return np.stack([100 + radius * np.sin(angle), 100 + radius * (1 - np.cos(angle))], axis=1)


def test_resampling_spaces_points_evenly_along_the_curve():
    curve = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 3.0]])  # a repeated point, uneven segments
    points = resample_by_arc_length(curve, 5)
    assert np.allclose(points, [[0, 0], [1, 0], [1, 1], [1, 2], [1, 3]])
    with pytest.raises(ValueError, match="polyline"):
        resample_by_arc_length(np.zeros((1, 2)), 5)


def test_route_similarity_is_zero_for_the_reference_and_measures_a_parallel_offset():
    reference = quarter_circle()
    same = route_similarity(reference[::3], reference)
    assert same["frechet"] < 1e-3 and same["dtw"] < 0.1 and same["area"] < 0.05
    line = np.stack([np.linspace(100, 200, 50), np.linspace(100, 150, 50)], axis=1)
    normal = np.array([-0.5, 1.0]) / np.hypot(0.5, 1.0)
    shifted = route_similarity(line + normal, line, n_points=200)
    assert shifted["frechet"] == pytest.approx(1.0, rel=1e-6)
    assert shifted["dtw"] == pytest.approx(200.0, rel=1e-3)  # 200 matched points, 1 m apart
    assert shifted["area"] == pytest.approx(np.hypot(100, 50), rel=1e-3)  # length x 1 m


def test_trim_at_goal_interpolates_the_crossing():
    trajectory = np.stack([np.arange(5.0) * 5, np.zeros(5)], axis=1)  # x = progress
    trimmed = trim_at_goal(trajectory, trajectory[:, 0], 12.0)
    assert np.allclose(trimmed, [[0, 0], [5, 0], [10, 0], [12, 0]])
    assert len(trim_at_goal(trajectory, trajectory[:, 0], 30.0)) == 5  # never reached: all of it
    assert np.allclose(trim_at_goal(trajectory, trajectory[:, 0], 10.0)[-1], [10, 0])


def test_summaries_and_paired_outcomes():
    runs = pd.DataFrame(
        {
            "route": ["a"] * 4,
            "seed": [0, 1, 0, 1],
            "mode": [MODES[False]] * 2 + [MODES[True]] * 2,
            "departure": [1.0, 0.0, 0.0, 1.0],
            "completed": [False, True, True, False],
            **{m: [4.0, 2.0, 1.0, 3.0] for m in SHAPE_METRICS},
            **{m: [0.5] * 4 for m in DRIVING_METRICS if m != "departure"},
        }
    )
    assert paired_outcomes(runs) == {"rescued": 1, "lost": 1, "both_departed": 0, "neither_departed": 0}
    summary = summarize(runs[runs["mode"] == MODES[False]])
    assert summary["frechet_mean"] == 3.0 and summary["frechet_std"] == 1.0
    assert summary["frechet_completed_mean"] == 2.0 and summary["n_completed"] == 1 and summary["departures"] == 1


@pytest.fixture(scope="module")
def steering_policy():
    """A 64x64 pilotnet policy whose classifier is sure of the rightmost bin (case 2 while near zero)."""
    torch.manual_seed(0)
    policy, preprocessor, postprocessor = pilotnet_policy()
    with torch.no_grad():
        policy.model.classification_head[-1].bias[10] = 30.0
    return policy, preprocessor, postprocessor


def make_env(**overrides):
    return lambda: CarilDrivingEnv(town="town_b", route="one_turn", image_size=(64, 64), **overrides)


def test_trials_log_the_policys_diagnostics_and_share_seeds_across_modes(steering_policy):
    policy, pre, post = steering_policy
    seeds = [3, 4, 5]
    disturbed = make_env(disturbance_sigma=0.1)
    without = run_trials(policy, pre, post, disturbed, seeds, correction=False, record_frames_of=4)
    with_ = run_trials(policy, pre, post, disturbed, seeds, correction=True)
    assert policy.config.correction_enabled  # restored after the trials
    for a, b in zip(without, with_, strict=True):
        assert a.seed == b.seed
        assert a.steps.loc[0, "lateral_offset"] == b.steps.loc[0, "lateral_offset"]  # same spawn per seed
    assert len({trial.steps.loc[0, "lateral_offset"] for trial in without}) == 3
    plain = without[0].steps
    assert (plain["policy_action"] == plain["regression"]).all()  # correction off: the raw regression
    assert not np.allclose(plain["applied_action"], plain["policy_action"])  # the disturbance is applied
    corrected = with_[0].steps
    assert (corrected["case"] == 2).all() and np.allclose(corrected["policy_action"], corrected["corrected"])
    assert corrected["corrected"].between(9 / 11, 1.0).all()  # inside the rightmost bin
    assert len(without[1].frames) == len(without[1].steps) and not without[0].frames


def test_trial_metrics_of_a_departure(steering_policy):
    policy, pre, post = steering_policy
    env = make_env()()
    (trial,) = run_trials(policy, pre, post, make_env(), [0], correction=True)
    assert trial.off_road and not trial.goal_reached  # steering hard right leaves the lane
    metrics = trial_metrics(trial, env.reference_path(), env.route_length, 100)
    assert metrics["departure"] == 1.0 and not metrics["completed"]
    assert metrics["case2_share"] == 1.0 and 0 < metrics["completion"] < 0.5
    assert metrics["max_abs_lateral"] > 1.0 and metrics["frechet"] > 10
