"""Closed-loop trials, route metrics and their summaries, on the real env with a small real policy."""

from dataclasses import fields

import numpy as np
import pandas as pd
import pytest
import torch

from caril_policy.evaluation.analysis.statistics import wilson_interval
from caril_policy.evaluation.closed_loop.arms import ARMS, ArmContext, LoadedPolicy
from caril_policy.evaluation.closed_loop.experiment import (
    DRIVING_METRICS,
    HANDOVER_METRICS,
    arm_statistics,
    paired_arms,
    stream_seed,
    summarize,
    trial_metrics,
)
from caril_policy.evaluation.closed_loop.rollout import run_trials
from caril_policy.evaluation.closed_loop.route_metrics import (
    SHAPE_METRICS,
    frechet_and_dtw,
    resample_by_arc_length,
    route_similarity,
    trim_at_goal,
)
from caril_policy.evaluation.pipeline import STAGES, run_pipeline
from caril_policy.evaluation.plan import EvalPlan
from caril_policy.sim import World, draw_scenarios, paper_scenarios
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


@pytest.mark.parametrize(("n", "m"), [(100, 100), (40, 70), (9, 1), (1, 6), (2, 2)])
def test_frechet_and_dtw_are_similaritymeasures_own_to_the_last_bit(n, m):
    import similaritymeasures

    rng = np.random.default_rng(n * 100 + m)
    ideal, driven = rng.normal(size=(n, 2)).cumsum(axis=0), rng.normal(size=(m, 2)).cumsum(axis=0)
    frechet, dtw = frechet_and_dtw(ideal, driven)
    assert frechet == similaritymeasures.frechet_dist(ideal, driven)
    assert dtw == similaritymeasures.dtw(ideal, driven)[0]


def test_trim_at_goal_interpolates_the_crossing():
    trajectory = np.stack([np.arange(5.0) * 5, np.zeros(5)], axis=1)  # x = progress
    trimmed = trim_at_goal(trajectory, trajectory[:, 0], 12.0)
    assert np.allclose(trimmed, [[0, 0], [5, 0], [10, 0], [12, 0]])
    assert len(trim_at_goal(trajectory, trajectory[:, 0], 30.0)) == 5  # never reached: all of it
    assert np.allclose(trim_at_goal(trajectory, trajectory[:, 0], 10.0)[-1], [10, 0])


def _trials_frame(departures: dict[str, list[int]], frechet: dict[str, list[float]]) -> pd.DataFrame:
    rows = []
    for arm, values in departures.items():
        for i, departed in enumerate(values):
            rows.append(
                {"run": f"r{i % 2}", "scenario": f"s{i // 2}", "arm": arm, "route_type": "one_turn"}
                | {"departure": float(departed), "completed": not departed, "frechet": frechet[arm][i]}
                | {m: 0.5 for m in SHAPE_METRICS if m != "frechet"}
                | {m: 0.5 for m in DRIVING_METRICS if m != "departure"}
                | {m: 0.0 for m in HANDOVER_METRICS}
            )
    return pd.DataFrame(rows)


def test_summaries_per_arm_and_paired_arms():
    trials = _trials_frame(
        {"caril": [0, 0, 1, 0], "regression": [1, 0, 0, 1]},
        {"caril": [1.0, 2.0, 9.0, 1.0], "regression": [9.0, 2.0, 1.0, 9.0]},
    )
    summary = summarize(trials[trials["arm"] == "regression"])
    assert summary["frechet_mean"] == 5.25 and summary["departures"] == 2 and summary["n_completed"] == 2
    assert summary["frechet_completed_mean"] == 1.5
    stats = arm_statistics(trials[trials["arm"] == "caril"])
    assert stats["departures"] == 1 and stats["departure_rate"] == 0.25 and stats["n_training_runs"] == 2
    assert stats["ci95"] == pytest.approx(wilson_interval(1, 4))
    assert stats["frechet"]["mean"] == 3.25 and stats["frechet_completed"]["mean"] == pytest.approx(4 / 3)
    pair = paired_arms(trials, "caril", "regression")
    assert (pair["rescued"], pair["lost"], pair["n_pairs"]) == (2, 1, 4)
    assert pair["frechet_difference"]["mean"] == pytest.approx(-2.0)


@pytest.fixture(scope="module")
def uncertain_policy() -> LoadedPolicy:
    """A 64x64 pilotnet policy whose classifier leans to the centre bin without being sure (case 4: the
    sampled correction draws around the regression)."""
    torch.manual_seed(1)
    policy, preprocessor, postprocessor = pilotnet_policy()
    with torch.no_grad():
        policy.model.classification_head[-1].bias[5] = 3.0
    return LoadedPolicy("untrained", policy, preprocessor, postprocessor)


WORLD = World(image_size=(64, 64))


def _seeds(scenarios, arm="caril", run=0):
    return [stream_seed(s, arm, run) for s in scenarios]


def test_trials_log_the_arms_diagnostics_and_share_scenarios_across_arms(steering_policy):
    scenarios = paper_scenarios("town_b", trials=3, routes=("one_turn",), base_seed=3)
    disturbed = WORLD.replace(disturbance_sigma=0.1)
    plain = ARMS["regression"].build(ArmContext(steering_policy))
    without = run_trials(plain, scenarios, disturbed, _seeds(scenarios), record_frames_of=1)
    with_ = run_trials(ARMS["caril"].build(ArmContext(steering_policy)), scenarios, disturbed, _seeds(scenarios))
    assert steering_policy.policy.config.correction_enabled  # arms never change the config
    for a, b in zip(without, with_, strict=True):
        assert a.seed == b.seed
        assert a.steps.loc[0, "lateral_offset"] == b.steps.loc[0, "lateral_offset"]  # same spawn per scenario
    assert len({trial.steps.loc[0, "lateral_offset"] for trial in without}) == 3
    steps = without[0].steps
    assert (steps["policy_action"] == steps["regression"]).all()  # correction off: the raw regression
    assert not np.allclose(steps["applied_action"], steps["policy_action"])  # the disturbance is applied
    corrected = with_[0].steps
    assert (corrected["case"] == 2).all() and np.allclose(corrected["policy_action"], corrected["corrected"])
    assert corrected["corrected"].between(9 / 11, 1.0).all()  # inside the rightmost bin
    assert len(without[1].frames) == len(without[1].steps) and not without[0].frames


def test_a_trial_gives_the_same_log_alone_and_in_batches_of_any_size(uncertain_policy):
    scenarios = draw_scenarios("train", 12)
    world = WORLD.replace(disturbance_sigma=0.1, max_steps=60)
    arm = ARMS["caril"].build(ArmContext(uncertain_policy))
    batch = run_trials(arm, scenarios, world, _seeds(scenarios))
    assert (batch[5].steps["case"] == 4).all()  # the sampled case-4 jitter draws from the trial's stream
    assert len({len(trial.steps) for trial in batch}) > 1  # trials leave the batch at different steps
    for index in (0, 5, 11):
        (alone,) = run_trials(arm, scenarios[index : index + 1], world, _seeds(scenarios)[index : index + 1])
        pd.testing.assert_frame_equal(alone.steps, batch[index].steps, check_exact=True)
    other_run = run_trials(arm, scenarios[:1], world, _seeds(scenarios[:1], run=1))
    assert not np.array_equal(other_run[0].steps["corrected"], batch[0].steps["corrected"])


def test_trial_metrics_of_a_departure(steering_policy):
    scenarios = paper_scenarios("town_b", trials=1, routes=("one_turn",))
    (trial,) = run_trials(ARMS["caril"].build(ArmContext(steering_policy)), scenarios, WORLD, _seeds(scenarios))
    assert trial.off_road and not trial.goal_reached  # steering hard right leaves the lane
    metrics = trial_metrics(trial, 100, fps=10)
    assert metrics["departure"] == 1.0 and not metrics["completed"]
    assert metrics["case2_share"] == 1.0 and 0 < metrics["completion"] < 0.5
    assert metrics["max_abs_lateral"] > 1.0 and metrics["frechet"] > 10


def test_the_parsers_arm_names_are_the_arm_table():
    from caril_policy.evaluation.closed_loop.arm_names import ARM_NAMES

    assert tuple(ARMS) == ARM_NAMES


def test_the_pipeline_enters_each_stage_once_in_order_and_replaces_the_output_only_at_the_end(tmp_path):
    assert [(stage.__module__.removeprefix("caril_policy.evaluation."), stage.__name__) for stage in STAGES] == [
        ("loading", "load_runs"),
        ("offline.predictions", "predict_offline"),
        ("closed_loop.contexts", "build_contexts"),
        ("closed_loop.jobs", "drive"),
        ("analysis.checkpoint_results", "analyse"),
        ("reporting.results_file", "write_results"),
        ("reporting.report_and_figures", "write_report_and_figures"),
    ]
    output = tmp_path / "eval"
    output.mkdir()
    (output / "results.json").write_text("{}")  # a previous run's, kept until every stage is done
    entered = []

    def entering(name):
        def stage(evaluation):
            assert (output / "results.json").is_file() and evaluation.output == tmp_path / "eval.partial"
            entered.append(name)
            (evaluation.output / f"{len(entered)}_{name}").touch()

        return stage

    plan = EvalPlan(**{f.name: None for f in fields(EvalPlan)} | {"output": output})
    run_pipeline(plan, [entering(stage.__name__) for stage in STAGES])
    assert entered == [stage.__name__ for stage in STAGES]
    assert sorted(p.name for p in output.iterdir()) == [f"{i}_{s.__name__}" for i, s in enumerate(STAGES, 1)]
    assert not (tmp_path / "eval.partial").exists()
