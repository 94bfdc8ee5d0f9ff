"""The correction rules beyond Algorithm 1: their pure functions, their fits on validation frames, the policy
setting that carries them in a checkpoint, and one rule's way from one ARMS entry to results and report."""

import json

import numpy as np
import pandas as pd
import pytest
import torch

from caril_policy import CarilConfig, CarilPolicy
from caril_policy.cli_support import ConfigError
from caril_policy.correction import (
    CORRECTION_RULES,
    CorrectionRule,
    class_expectation,
    confidence_blend,
    correct,
    correct_steering,
    disagreement_gate,
    learned_gate,
)
from caril_policy.correction_fit import MIN_FRAMES, fit_disagreement_threshold, fit_gate
from caril_policy.evaluation import cli as eval_cli
from caril_policy.evaluation.analysis.improved_choice import CANDIDATES
from caril_policy.evaluation.analysis.statistics import adjust_pairs
from caril_policy.evaluation.closed_loop.arm_names import ARM_NAMES, IMPROVED
from caril_policy.evaluation.closed_loop.arms import ARMS, ArmContext, LoadedPolicy
from caril_policy.evaluation.closed_loop.rollout import run_trials
from caril_policy.evaluation.offline import calibrate
from caril_policy.sim import World, draw_scenarios
from caril_policy.steering import bin_centers, bin_edges
from tests.synthetic import pilotnet_policy

EDGES = bin_edges(11)
CENTRES = bin_centers(EDGES)
NEW_ARMS = ("caril_disagreement", "caril_blend", "caril_learned_gate", "oracle_gate")


def _probs(peaks: list[int], sure: float = 0.8) -> torch.Tensor:
    probs = torch.full((len(peaks), 11), (1 - sure) / 10)
    probs[torch.arange(len(peaks)), torch.tensor(peaks)] = sure
    return probs


def test_disagreement_gate_takes_the_class_expectation_only_above_its_threshold():
    probs = _probs([5, 10])  # class centres 0 and 0.909
    regression = torch.tensor([0.05, 0.0])  # disagreements 0.05 and 0.909
    steered = disagreement_gate(regression, probs, EDGES, threshold=0.1)
    assert steered[0] == regression[0]
    assert steered[1] == pytest.approx(float(class_expectation(probs, EDGES)[1]))
    assert torch.equal(disagreement_gate(regression, probs, EDGES, threshold=2.0), regression)


def test_blend_weights_the_class_expectation_by_max_p():
    probs, regression = _probs([10, 0], sure=0.7), torch.tensor([0.0, 0.4])
    expected = 0.7 * class_expectation(probs, EDGES) + 0.3 * regression
    assert torch.allclose(confidence_blend(regression, probs, EDGES), expected)


def test_learned_gate_picks_the_class_head_where_its_logit_is_positive():
    probs, regression = _probs([10, 10]), torch.tensor([0.9, 0.0])  # disagreements ~0 and 0.909
    gate = (-0.5, 0.0, 0.0, 1.0)  # class head when disagreement > 0.5
    steered = learned_gate(regression, probs, EDGES, gate)
    assert steered[0] == regression[0] and steered[1] == pytest.approx(float(class_expectation(probs, EDGES)[1]))


def test_every_rule_keeps_algorithm_1s_diagnostics_and_the_default_is_algorithm_1():
    probs, regression = _probs([5, 10, 2], sure=0.95), torch.tensor([0.0, -0.3, 0.5])
    paper = correct_steering(regression, probs, EDGES, mode="expected")
    assert torch.equal(correct(regression, probs, EDGES, mode="expected").steering, paper.steering)
    rules = [
        CorrectionRule("disagreement", threshold=0.1),
        CorrectionRule("blend"),
        CorrectionRule("learned_gate", gate=(0.0, 1.0, 0.0, 0.0)),
    ]
    for rule in rules:
        result = correct(regression, probs, EDGES, rule, mode="expected")
        assert torch.equal(result.case, paper.case) and torch.equal(result.confidence, paper.confidence)
    assert set(CORRECTION_RULES) == {"algorithm1", *(r.name for r in rules)}
    with pytest.raises(ValueError, match="threshold"):
        CorrectionRule("disagreement")
    with pytest.raises(ValueError, match="4 gate values"):
        CorrectionRule("learned_gate", gate=(1.0,))


def _frames(n: int, class_better: np.ndarray) -> dict:
    """Validation frames: where ``class_better`` the regression is 0.5 off and the classifier sure of the
    label's bin; elsewhere the regression is 0.01 off and the classifier, less sure, agrees with it."""
    rng = np.random.default_rng(0)
    target = rng.uniform(-0.8, 0.8, n)
    regression = np.where(class_better, target + 0.5, target + 0.01)
    to_bin = lambda values: np.clip(np.floor((values + 1) / (2 / 11)).astype(int), 0, 10)  # noqa: E731
    logits = np.full((n, 11), -2.0)
    logits[np.arange(n), np.where(class_better, to_bin(target), to_bin(regression))] = np.where(class_better, 3.0, 1.0)
    return {"regression": regression, "target": target, "logits": logits}


def _error(steered: torch.Tensor, frames: dict) -> float:
    return float((steered - torch.as_tensor(frames["target"])).abs().mean())


def test_the_fits_pick_the_better_head_on_validation_frames():
    frames = _frames(200, np.arange(200) % 2 == 0)
    regression = torch.as_tensor(frames["regression"])
    probs, edges = torch.as_tensor(frames["logits"]).softmax(dim=1), EDGES.double()
    alone = _error(regression, frames)
    threshold = fit_disagreement_threshold(frames, EDGES)
    assert _error(disagreement_gate(regression, probs, edges, threshold), frames) < alone / 2
    gate = fit_gate(frames, EDGES)
    assert len(gate) == 4 and _error(learned_gate(regression, probs, edges, gate), frames) < alone / 2


def test_the_gate_fit_refuses_one_class_and_too_few_frames():
    with pytest.raises(ValueError, match="one class"):
        fit_gate(_frames(100, np.ones(100, dtype=bool)), EDGES)
    with pytest.raises(ValueError, match=f"at least {MIN_FRAMES} validation frames"):
        fit_gate(_frames(MIN_FRAMES - 1, np.arange(MIN_FRAMES - 1) % 2 == 0), EDGES)
    with pytest.raises(ValueError, match=f"at least {MIN_FRAMES}"):
        fit_disagreement_threshold(_frames(10, np.ones(10, dtype=bool)), EDGES)


def test_a_checkpoint_saved_with_a_rule_reloads_with_it_and_select_action_applies_it(tmp_path):
    torch.manual_seed(0)
    policy, preprocessor, _ = pilotnet_policy()
    policy.config.correction_rule, policy.config.correction_disagreement_threshold = "disagreement", 0.0
    policy.save_pretrained(tmp_path / "model")
    reloaded = CarilPolicy.from_pretrained(tmp_path / "model")
    assert reloaded.config.rule() == CorrectionRule("disagreement", threshold=0.0)
    images = preprocessor({"observation.images.front": torch.rand(3, 3, 64, 64)})
    action = reloaded.select_action(images)
    step = reloaded.last_step
    expected = class_expectation(step.probs, reloaded.bin_edges)  # threshold 0: the class head everywhere it differs
    gap = (step.regression - bin_centers(reloaded.bin_edges)[step.probs.argmax(1)]).abs()
    assert torch.allclose(action[:, 0], torch.where(gap > 0, expected, step.regression).clamp(-1, 1))
    paper = reloaded.select_action(images, rule=CorrectionRule())  # an arm's override, the config untouched
    assert not torch.allclose(paper, action) and reloaded.config.correction_rule == "disagreement"


def _save(policy, preprocessor, postprocessor, path):
    policy.config.steering_range_rad = 0.6
    for part in (policy, preprocessor, postprocessor):
        part.save_pretrained(path)
    return path


def _mild_policy():
    """An untrained policy whose classifier leans to the centre bin: closer to some labels than the regression."""
    torch.manual_seed(1)
    policy, preprocessor, postprocessor = pilotnet_policy()
    with torch.no_grad():
        policy.model.classification_head[-1].bias[5] = 2.0
    return policy, preprocessor, postprocessor


def test_caril_calibrate_fits_a_rule_on_validation_frames_and_writes_it_into_the_checkpoint(tmp_path, steering_dataset):
    checkpoint = _save(*_mild_policy(), tmp_path / "model")
    args = ["--checkpoint", str(checkpoint), "--dataset", str(steering_dataset.root), "--rule", "learned_gate"]
    assert calibrate.main([*args, "--write"]) == 0
    config = CarilPolicy.from_pretrained(checkpoint).config
    assert config.correction_rule == "learned_gate" and len(config.correction_gate) == 4
    torch.manual_seed(0)
    sure, *processors = pilotnet_policy()
    with torch.no_grad():  # sure of the rightmost bin: on these frames the regression is always the closer head
        sure.model.classification_head[-1].bias[10] = 30.0
    sure_path = _save(sure, *processors, tmp_path / "sure")
    before = (sure_path / "config.json").read_text()
    assert calibrate.main(["--checkpoint", str(sure_path), *args[2:], "--write"]) == 1
    assert (sure_path / "config.json").read_text() == before


def test_the_policy_setting_is_checked_and_names_its_flag():
    common = {"backbone": "pilotnet", "pretrained_backbone_weights": None}
    with pytest.raises(ConfigError, match=r"--policy\.correction_rule is 'vote'"):
        CarilConfig(**common, correction_rule="vote")
    with pytest.raises(ConfigError, match=r"--policy\.correction_gate"):
        CarilConfig(**common, correction_rule="learned_gate")
    with pytest.raises(ConfigError, match=r"--policy\.correction_disagreement_threshold"):
        CarilConfig(**common, correction_rule="disagreement")
    assert CarilConfig(**common).rule() == CorrectionRule("algorithm1")


def test_the_oracle_gate_steers_with_the_head_closer_to_the_expert(steering_policy):
    scenarios = draw_scenarios("train", 2, base_seed=3)
    (trial, _) = run_trials(
        ARMS["oracle_gate"].build(ArmContext(steering_policy)), scenarios, World(image_size=(64, 64)), [1, 2]
    )
    steps = trial.steps
    best = np.minimum(steps["regression_error"].abs(), steps["class_error"].abs())
    bounded = steps["regression"].clip(-1, 1)  # scale 1: action units are model units
    assert np.allclose(
        steps["policy_action"],
        np.where(best == steps["class_error"].abs(), steps["class_expectation"], bounded),
        atol=1e-6,
    )
    assert np.allclose(steps["action_error"].abs(), best, atol=1e-5)


def test_the_new_rules_are_arms_listed_for_the_command_line():
    assert set(NEW_ARMS) <= set(ARMS) and tuple(ARMS) == ARM_NAMES
    assert ARMS["caril_learned_gate"].needs == ARMS["caril_disagreement"].needs == "validation"
    with pytest.raises(ValueError, match="pass --val-dataset"):
        ARMS["caril_learned_gate"].build(ArmContext(pilotnet_loaded()))


def pilotnet_loaded() -> LoadedPolicy:
    policy, preprocessor, postprocessor = pilotnet_policy()
    return LoadedPolicy("untrained", policy, preprocessor, postprocessor)


def _eval(checkpoint, dataset: str, output, arms, *extra) -> dict:
    code = eval_cli.main(
        [
            *("--checkpoint", str(checkpoint), "--test-dataset", dataset, "--val-dataset", dataset),
            *("--arms", ",".join(arms), "--conditions", "nominal", "--scenarios", "2", "--mc-passes", "2"),
            *("--workers", "1", "--output", str(output), *extra),
        ]
    )
    assert code in (0, None)
    return json.loads((output / "results.json").read_text())


def test_rules_reach_results_and_report_and_the_tune_streams_choice_is_the_improved_arm(tmp_path, steering_dataset):
    """caril-eval on a saved tiny checkpoint, first on the tune stream: every new arm is in results.json and
    report.md, and the candidates' choice is recorded; then on the evaluation stream with that choice: the
    caril_improved arm drives exactly the chosen rule and is in the primary comparisons."""
    checkpoint = _save(*_mild_policy(), tmp_path / "pretrained_model")
    arms, dataset = ("caril", "classification_only", *NEW_ARMS), str(steering_dataset.root)
    results = _eval(checkpoint, dataset, tmp_path / "tune", arms, "--scenario-stream", "tune")
    report = (tmp_path / "tune" / "report.md").read_text()
    for arm in NEW_ARMS:
        assert arm in results["arms"] and arm in results["conditions"]["nominal"]["arms"] and arm in report
    paired = results["conditions"]["nominal"]["paired"]
    named = {f"{other}__vs__{rule}" for rule in NEW_ARMS for other in ("caril", "classification_only")}
    assert named <= set(paired) and all(paired[key]["family"] == "secondary" for key in named)
    assert set(results["primary"]) == {"caril__vs__classification_only"}  # no regression arm ran
    assert results["setup"]["scenario_stream"] == "tune"
    explained = results["explain"]["nominal"]  # a condition outside every axis
    assert all(explained[arm]["n_steps"] > 0 for arm in arms) and "## Why one head does better" in report
    choice = results["improved_correction"]
    assert set(choice["candidates"]) == set(CANDIDATES) and choice["conditions"] == ["nominal"]
    rank = {arm: (c["departure_rate"], c["mean_abs_action_error"]) for arm, c in choice["candidates"].items()}
    assert rank[choice["chosen"]] == min(rank.values()) and f"chooses **{choice['chosen']}**" in report
    for arm, c in choice["candidates"].items():  # counts, so a tie-break a rounded rate hides can be checked
        assert f"{arm} departed in {round(c['departure_rate'] * c['n_trials'])} of {c['n_trials']} trials" in report

    chosen = choice["chosen"]
    evaluated = _eval(
        checkpoint,
        dataset,
        tmp_path / "eval",
        ("caril", "classification_only", IMPROVED, chosen),
        "--improved-correction",
        str(tmp_path / "tune" / "results.json"),
    )
    trials = pd.read_csv(tmp_path / "eval" / "trials.csv").set_index(["arm", "scenario"])
    for column in ("departure", "frechet", "steps", "final_x"):  # the same rule: the same drive
        assert trials.loc[IMPROVED, column].tolist() == trials.loc[chosen, column].tolist()
    assert evaluated["improved_correction"]["chosen"] == chosen and evaluated["setup"]["scenario_stream"] == "eval"
    assert {f"{IMPROVED}__vs__caril", f"{IMPROVED}__vs__classification_only"} <= set(evaluated["primary"])
    assert evaluated["primary"][f"{IMPROVED}__vs__caril"]["nominal"]["family"] == "primary"
    assert "Does the improved correction beat both heads" in (tmp_path / "eval" / "report.md").read_text()


@pytest.mark.parametrize(
    ("arms", "choice", "message"),
    [
        ("caril_improved", None, "needs --improved-correction"),
        ("caril", "tune", "add caril_improved to --arms"),
        ("caril_improved", "eval", "must come from a caril-eval --scenario-stream tune run"),
        ("caril_improved", "other", "the choice was made with the checkpoints"),
        ("caril_improved", "missing", "not a readable caril-eval results.json"),
    ],
)
def test_caril_eval_refuses_an_improved_correction_it_cannot_trust(tmp_path, capsys, arms, choice, message):
    checkpoint = _save(*_mild_policy(), tmp_path / "pretrained_model")
    runs = {"pretrained_model": {"final": str(checkpoint)}}
    setups = {"tune": ("tune", runs), "eval": ("eval", runs), "other": ("tune", {"x": {"final": "elsewhere"}})}
    args = ["--checkpoint", str(checkpoint), "--arms", arms, "--output", str(tmp_path / "eval")]
    if choice is not None:
        path = tmp_path / "tune.json"
        if choice in setups:
            stream, used = setups[choice]
            setup = {"scenario_stream": stream, "runs": used}
            path.write_text(json.dumps({"setup": setup, "improved_correction": {"chosen": "caril_blend"}}))
        args += ["--improved-correction", str(path)]
    with pytest.raises(SystemExit) as exit_info:
        eval_cli.main(args)
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_a_primary_pair_held_in_the_other_order_is_reported_in_the_named_order():
    """The arms' order makes a condition's pair classification_only__vs__caril; the primary test is
    caril - classification_only."""
    pair = {
        "rescued": 1,
        "lost": 4,
        "mcnemar_p": 0.4,
        "run_p": 0.3,
        "departure_difference": {"mean": 0.1, "ci95": [0.02, 0.2]},
        "run_differences": {"r1": 0.05, "r2": 0.15},
    }
    primary: dict = {}
    adjust_pairs({"held_out": {"paired": {"classification_only__vs__caril": pair}}}, primary, set())
    assert list(primary) == ["caril__vs__classification_only"]
    test = primary["caril__vs__classification_only"]["held_out"]
    assert test["difference"] == -0.1 and test["ci95"] == [-0.2, -0.02]
    assert test["run_differences"] == {"r1": -0.05, "r2": -0.15} and test["family"] == "primary"
    assert pair["departure_difference"]["mean"] == 0.1  # the condition's own pair is left as it is


def test_caril_eval_refuses_a_tune_stream_for_the_paper_routes(tmp_path, capsys):
    args = ["--checkpoint", str(tmp_path / "none"), "--conditions", "nominal,paper", "--scenario-stream", "tune"]
    with pytest.raises(SystemExit) as exit_info:
        eval_cli.main([*args, "--output", str(tmp_path / "eval")])
    assert exit_info.value.code == 2 and "paper drive(s) the paper's fixed routes" in capsys.readouterr().err
