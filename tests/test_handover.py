"""Hand-over to the expert: thresholds from a target rate, control handed back after the hold time."""

import numpy as np
import pandas as pd
import pytest

from caril_policy.evaluation.analysis.handover_area import anchored_area, handover_summaries
from caril_policy.evaluation.closed_loop.arms import DIAGNOSTICS, ArmContext, LoadedPolicy, arm_spec
from caril_policy.evaluation.closed_loop.handover import HandoverArm, handover_metrics, threshold_for_rate
from caril_policy.evaluation.closed_loop.rollout import run_trials
from caril_policy.sim import World, paper_scenarios
from tests.synthetic import pilotnet_policy


def test_the_threshold_from_a_target_rate_hits_that_rate_on_held_out_data():
    rng = np.random.default_rng(0)
    validation, held_out = rng.gamma(2.0, size=20_000), rng.gamma(2.0, size=20_000)
    for rate in (0.02, 0.1, 0.3):
        threshold = threshold_for_rate(validation, rate)
        assert np.mean(held_out > threshold) == pytest.approx(rate, abs=0.01)
    with pytest.raises(ValueError, match=r"in \(0, 1\)"):
        threshold_for_rate(validation, 1.5)


class SpikeAtStep:
    """A base arm that steers 0 and reports entropy 1 at step ``spike`` only (0 otherwise)."""

    def __init__(self, spike: int):
        self.spike = spike

    def begin(self, stream_seeds):
        self.steps = [0] * len(stream_seeds)

    def act(self, observation, rows, expert):
        batch = len(expert)
        entropy = np.zeros(batch)
        for j, r in enumerate(rows):
            entropy[j] = 1.0 if self.steps[r] == self.spike else 0.0
            self.steps[r] += 1
        diagnostics = {key: np.full(batch, np.nan) for key in DIAGNOSTICS} | {
            "entropy": entropy,
            "case": np.zeros(batch),
        }
        return np.zeros((batch, 1), dtype=np.float32), diagnostics | {"policy_action": np.zeros(batch)}


def test_the_expert_drives_for_the_hold_time_then_hands_back():
    scenarios = paper_scenarios("town_b", trials=2, routes=("one_turn",))
    world = World(image_size=(16, 16), max_steps=40, initial_offset=0.5)
    arm = HandoverArm(SpikeAtStep(spike=5), "entropy", threshold=0.5, hold=7)
    trials = run_trials(arm, scenarios, world, stream_seeds=[1, 2])
    for trial in trials:
        steps = trial.steps
        driving = steps["expert_driving"].to_numpy()
        assert np.flatnonzero(driving).tolist() == list(range(5, 12))  # steps 5-11, then back to the policy
        assert (steps.loc[driving == 0, "applied_action"] == 0.0).all()
        assert (steps.loc[driving == 1, "applied_action"] != 0.0).any()  # the expert's own steering
        metrics = handover_metrics(driving, trial.progress(), fps=10)
        assert metrics["interventions"] == 1.0 and 0.1 < metrics["expert_share"] < 0.3
        assert metrics["interventions_per_km"] == pytest.approx(1000 / trial.progress()[-1])


def test_random_hand_over_draws_from_the_trials_own_stream():
    loaded = LoadedPolicy("untrained", *pilotnet_policy(size=64))
    arm = arm_spec("handover:random:0.2").build(ArmContext(loaded))
    scenarios = paper_scenarios("town_b", trials=3, routes=("straight",))
    world = World(image_size=(64, 64), max_steps=60)
    together = run_trials(arm, scenarios, world, stream_seeds=[4, 5, 6])
    (alone,) = run_trials(arm, scenarios[1:2], world, stream_seeds=[5])
    assert np.array_equal(alone.steps["expert_driving"], together[1].steps["expert_driving"])
    share = np.mean([t.steps["expert_driving"].mean() for t in together])
    assert 0.2 < share < 0.9  # triggered on ~20% of steps, each held for 10


def test_hand_over_arm_names_are_checked():
    with pytest.raises(ValueError, match="unknown hand-over score"):
        arm_spec("handover:vibes:0.1")
    with pytest.raises(ValueError, match=r"must be in \(0, 1\)"):
        arm_spec("handover:entropy:2")
    with pytest.raises(ValueError, match="needs a validation set"):
        arm_spec("handover:entropy:0.1").build(ArmContext(LoadedPolicy("x", *pilotnet_policy(size=64))))


def test_the_area_of_a_hand_made_curve_between_its_anchors():
    # (0, 0.6) -> (0.2, 0.4) -> (0.5, 0.1) -> (1, 0): 0.1 + 0.075 + 0.025, whatever order the points come in
    assert anchored_area([0.5, 0.2], [0.1, 0.4], policy_alone=0.6, expert_alone=0.0) == pytest.approx(0.2)
    assert anchored_area([], [], policy_alone=0.6, expert_alone=0.2) == pytest.approx(0.4)  # the chord


def test_the_sweep_is_anchored_at_the_policy_alone_and_the_expert_alone_per_run():
    def trial(run, arm, departure, share=0.0):
        return {"run": run, "arm": arm, "departure": departure, "expert_share": share}

    rows = [trial("all_runs", "expert", False, 1.0)]  # driven once: the anchor at share 1 of every run
    for run, policy_departs in (("a", True), ("b", False)):
        rows += [trial(run, "regression", policy_departs), trial(run, "handover:entropy:0.1", False, 0.5)]
        rows += [trial(run, "handover:random:0.1", policy_departs, 0.5)]
    trials = pd.DataFrame(rows)
    curves = {score: {"0.1": {"expert_share": {"mean": 0.5}}} for score in ("entropy", "random")}
    statistics = {arm: {"departure_rate": 0.5, "ci95": [0.1, 0.9]} for arm in ("regression", "expert")}
    summaries = handover_summaries(trials, curves, statistics)
    entropy = summaries["entropy"]
    assert entropy["run_areas"] == {"a": pytest.approx(0.25), "b": 0.0}  # a: the policy alone departs
    assert entropy["area"] == pytest.approx(0.125) and entropy["ci95"][0] < 0.125 < entropy["ci95"][1]
    assert summaries["random"]["run_areas"] == {"a": pytest.approx(0.75), "b": 0.0}  # departs at share 0.5 too
    assert entropy["vs_random"]["difference"] == pytest.approx(-0.25)
    assert entropy["policy_alone"]["arm"] == "regression" and entropy["expert_alone"]["arm"] == "expert"
