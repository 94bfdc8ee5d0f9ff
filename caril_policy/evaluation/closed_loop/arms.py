"""Arms of the closed-loop experiment: a policy (one checkpoint, or several) plus how it acts.

An arm is one entry of :data:`ARMS`: a name, a sentence for the report, and a builder that turns an
:class:`ArmContext` (this training run's checkpoint and what else the experiment has: every run's
checkpoint, a fitted temperature, other training configurations) into an object with
``begin(stream_seeds)`` (a new batch of trials, one random stream per trial) and
``act(observation, rows, expert)`` (steer the active trials ``rows``; ``expert`` holds the world's
expert (safety driver) action for every row; the observation batch may hold padding after
``len(rows)`` rows, whose outputs are discarded and which must not draw from any trial's stream;
returns actions and the per-step :data:`DIAGNOSTICS` for every row of the batch). The rollout,
the metrics and the report only ever see arm names; adding an arm is adding an entry here.

A ``shared`` arm is one policy for all training runs (the ensemble): it is driven once, not once per run.
Arms never change a policy's config: they pass how to act with each call.
"""

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from lerobot.policies.factory import make_pre_post_processors

from caril_policy.correction import CorrectionRule, class_expectation, correct_steering
from caril_policy.correction_fit import fit_disagreement_threshold, fit_gate
from caril_policy.evaluation.closed_loop.arm_names import (  # noqa: F401  (re-exported)
    ALIASES,
    DEFAULT_ARMS,
    EXPERT,
    HANDOVER,
    HANDOVER_SCORES,
    IMPROVED,
    MC_PASSES,
    SHARED_RUN,
    handover_base,
    handover_name,
)
from caril_policy.evaluation.closed_loop.handover import DEFAULT_HOLD, RANDOM_SCORE, HandoverArm, threshold_for_rate
from caril_policy.evaluation.closed_loop.lerobot_arm import LerobotArm, LoadedLerobotPolicy
from caril_policy.modeling_caril import CarilPolicy
from caril_policy.steering import to_action_units
from caril_policy.uncertainty import ensemble_spread, mc_dropout, single_pass_scores

# Per-step diagnostics every arm reports (NaN where an arm has none), in action units where steering;
# the scores are those of caril_policy.uncertainty.SCORES (model units).
DIAGNOSTICS = (
    "regression",
    "class_expectation",
    "confidence",
    "entropy",
    "disagreement",
    "mc_std",
    "ensemble_std",
    "case",
    "class_bin",
    "regression_bin",
    "corrected",
    "policy_action",
    "expert_driving",
)
MC_STREAM = 0x3C  # the MC-dropout masks' stream is derived from the trial's stream seed with this word


@dataclass(frozen=True)
class LoadedPolicy:
    """A checkpoint with its LeRobot processors."""

    path: str
    policy: CarilPolicy
    preprocessor: Any
    postprocessor: Any


def load_policy(path: str | Path, device: str = "cpu") -> LoadedPolicy:
    """A trained policy and its LeRobot processors from a ``pretrained_model`` directory or Hub repo."""
    policy = CarilPolicy.from_pretrained(path)
    policy.to(device)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        policy.config,
        pretrained_path=str(path),
        preprocessor_overrides={"device_processor": {"device": device}},
    )
    return LoadedPolicy(str(path), policy, preprocessor, postprocessor)


@dataclass(frozen=True)
class ArmContext:
    """What an arm can be built from, for one training run and checkpoint."""

    loaded: LoadedPolicy  # this run's checkpoint
    runs: tuple[LoadedPolicy, ...] = ()  # every run's checkpoint with the same label
    temperature: float | None = None  # fitted on the validation set for this checkpoint
    baselines: dict[str, LoadedPolicy] = field(default_factory=dict)  # other training configurations
    mc_passes: int = MC_PASSES
    validation: dict[str, np.ndarray] | None = None  # each score on the validation frames (hand-over thresholds)
    hold: int = DEFAULT_HOLD  # hand-over hold time [steps]
    policies: dict[str, LoadedLerobotPolicy] = field(default_factory=dict)  # --policy NAME -> this run's policy
    improved: str | None = None  # the candidate arm chosen as the improved correction on the tune stream


class Arm(Protocol):
    def begin(self, stream_seeds: list[int]) -> None: ...

    def act(
        self, observation: dict, rows: list[int], expert: np.ndarray
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]: ...


def _generators(seeds: list[int], device, word: int | None = None) -> list[torch.Generator]:
    if word is not None:
        seeds = [int(np.random.SeedSequence([seed, word]).generate_state(1)[0]) for seed in seeds]
    return [torch.Generator(device=device).manual_seed(seed) for seed in seeds]


class CarilArm:
    """The CARIL network through ``select_action``: the correction on (``"sampled"`` / ``"expected"``,
    at a given temperature, with a correction ``rule``: the policy's own when ``None``) or off;
    ``steer="class_expectation"`` steers with the classification head's expected bin centre instead, and
    ``steer="oracle_gate"`` with whichever head is closer to the expert's steering at that state (an upper
    bound: no deployed policy knows the expert's action). Logs CARIL's scores and, with ``monitor_mc``, the
    MC-dropout std as a monitor (a second encoder pass; masks from a stream of its own, so it never changes
    the action)."""

    def __init__(
        self,
        loaded: LoadedPolicy,
        correction: bool,
        mode: str = "sampled",
        temperature: float | None = None,
        steer: str = "policy",
        mc_passes: int = MC_PASSES,
        monitor_mc: bool = False,
        rule: CorrectionRule | None = None,
    ):
        self.loaded, self.correction, self.mode, self.temperature = loaded, correction, mode, temperature
        self.rule = rule
        self.steer, self.mc_passes, self.monitor_mc = steer, mc_passes, monitor_mc
        self.generators: list[torch.Generator] = []
        self.mc_generators: list[torch.Generator] = []

    def begin(self, stream_seeds: list[int]) -> None:
        self.loaded.policy.reset()
        device = self.loaded.policy.bin_edges.device
        self.generators = _generators(stream_seeds, device)
        self.mc_generators = _generators(stream_seeds, device, MC_STREAM)
        self.padding = torch.Generator(device=device).manual_seed(0)

    def act(self, observation: dict, rows: list[int], expert: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        policy, scale = self.loaded.policy, self.loaded.policy.config.steering_scale
        batch = self.loaded.preprocessor(observation)
        pad = [self.padding] * (len(batch[policy.image_key]) - len(rows))
        raw = policy.select_action(
            batch,
            correction=self.correction,
            mode=self.mode,
            temperature=self.temperature,
            rule=self.rule,
            generators=[self.generators[r] for r in rows] + pad,
        )
        step = policy.last_step
        if self.steer == "class_expectation":
            raw = to_action_units(class_expectation(step.probs, policy.bin_edges), scale).unsqueeze(1)
        elif self.steer == "oracle_gate":
            raw = _closer_to_expert(step, policy, expert).unsqueeze(1)
        action = self.loaded.postprocessor(raw).numpy()
        scores = single_pass_scores(step.regression, step.correction, policy.bin_edges)
        diagnostics = _diagnostics(step.regression, step.probs, step.correction, raw[:, 0], policy)
        diagnostics["disagreement"] = scores["disagreement"]
        if self.monitor_mc:
            generators = [self.mc_generators[r] for r in rows] + pad
            passes, _ = mc_dropout(policy.model, batch[policy.image_key], self.mc_passes, generators, step.encoded)
            diagnostics["mc_std"] = passes.std(dim=0, correction=0)
        return action, _numpy(diagnostics) | {"policy_action": action[:, 0]}


def _closer_to_expert(step, policy: CarilPolicy, expert: np.ndarray) -> torch.Tensor:
    """Per row, the head (bounded regression or class expectation, action units) closer to ``expert``."""
    scale = policy.config.steering_scale
    regression = to_action_units(step.regression.clamp(-1.0, 1.0), scale)
    classes = to_action_units(class_expectation(step.probs, policy.bin_edges), scale)
    target = torch.as_tensor(expert, dtype=regression.dtype, device=regression.device)
    return torch.where((regression - target).abs() <= (classes - target).abs(), regression, classes)


class McDropoutArm:
    """Steers with the mean regression of ``passes`` MC-dropout passes; logs their std."""

    def __init__(self, loaded: LoadedPolicy, passes: int = MC_PASSES):
        self.loaded, self.passes = loaded, passes

    def begin(self, stream_seeds: list[int]) -> None:
        device = self.loaded.policy.bin_edges.device
        self.generators = _generators(stream_seeds, device, MC_STREAM)
        self.padding = torch.Generator(device=device).manual_seed(0)

    @torch.no_grad()
    def act(self, observation: dict, rows: list[int], expert: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        policy = self.loaded.policy
        images = self.loaded.preprocessor(observation)[policy.image_key]
        pad = [self.padding] * (len(images) - len(rows))
        regressions, probs = mc_dropout(policy.model, images, self.passes, [self.generators[r] for r in rows] + pad)
        mean, std = ensemble_spread(regressions)
        return _from_mean(self.loaded, mean, probs.mean(dim=0), {"mc_std": std})


class EnsembleArm:
    """Steers with the mean regression of several training runs' networks; logs their std."""

    def __init__(self, members: tuple[LoadedPolicy, ...]):
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least 2 training runs, got {len(members)}")
        self.members = members

    def begin(self, stream_seeds: list[int]) -> None:
        pass

    @torch.no_grad()
    def act(self, observation: dict, rows: list[int], expert: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        outputs = []
        for member in self.members:
            images = member.preprocessor(observation)[member.policy.image_key]
            regression, logits = member.policy.model(images)
            outputs.append((regression, logits.softmax(dim=1)))
        mean, std = ensemble_spread(torch.stack([r for r, _ in outputs]))
        probs = torch.stack([p for _, p in outputs]).mean(dim=0)
        return _from_mean(self.members[0], mean, probs, {"ensemble_std": std})


def _from_mean(loaded: LoadedPolicy, mean: torch.Tensor, probs: torch.Tensor, extra: dict) -> tuple:
    """Action and diagnostics of an arm that steers with ``mean`` (model units); the correction's
    diagnostics are computed on (mean, probs) but not applied."""
    policy = loaded.policy
    scale = policy.config.steering_scale
    correction = correct_steering(mean, probs, policy.bin_edges, tau=policy.config.correction_tau, mode="expected")
    raw = to_action_units(mean.clamp(-1.0, 1.0), scale).unsqueeze(1)  # bounded as select_action bounds it
    action = loaded.postprocessor(raw).numpy()
    scores = single_pass_scores(mean, correction, policy.bin_edges)
    diagnostics = _diagnostics(mean, probs, correction, raw[:, 0], policy)
    diagnostics |= {"disagreement": scores["disagreement"]} | extra
    return action, _numpy(diagnostics) | {"policy_action": action[:, 0]}


def _diagnostics(regression, probs, correction, steered, policy: CarilPolicy) -> dict:
    scale = policy.config.steering_scale
    return {
        "regression": to_action_units(regression, scale),
        "class_expectation": to_action_units(class_expectation(probs, policy.bin_edges), scale),
        "confidence": correction.confidence,
        "entropy": correction.entropy,
        "case": correction.case,
        "class_bin": correction.class_bin,
        "regression_bin": correction.regression_bin,
        "corrected": steered,
    }


def _numpy(values: dict) -> dict[str, np.ndarray]:
    """Every diagnostic as a numpy array, NaN columns for the scores an arm does not compute."""
    batch = len(values["regression"])
    arrays = {key: value.detach().cpu().numpy() for key, value in values.items()}
    arrays.setdefault("expert_driving", np.zeros(batch))
    return {key: arrays.get(key, np.full(batch, np.nan)) for key in DIAGNOSTICS if key != "policy_action"}


class ExpertArm:
    """The world's own controller (the expert that recorded the demonstrations, without its recording
    noise): the ceiling of every condition, and the proof that a level can be driven at all."""

    def begin(self, stream_seeds: list[int]) -> None:
        pass

    def act(self, observation: dict, rows: list[int], expert: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        action = np.asarray(expert, dtype=np.float32)[:, None]
        nothing = np.full(len(action), np.nan)
        return action, {key: nothing for key in DIAGNOSTICS} | {"expert_driving": np.ones(len(action))} | {
            "policy_action": action[:, 0]
        }


@dataclass(frozen=True)
class ArmSpec:
    name: str
    description: str
    build: Callable[[ArmContext], Arm]
    shared: bool = False  # one policy for all training runs: driven once
    needs: str | None = None  # "validation", "ensemble" or a baseline's name: checked before any work


def _needs_temperature(context: ArmContext) -> float:
    if context.temperature is None:
        raise ValueError("the caril_calibrated arm needs a fitted temperature (pass --val-dataset)")
    return context.temperature


def _fitted_rule(context: ArmContext, name: str) -> CorrectionRule:
    """The rule ``name`` with its parameter fitted on this run's validation frames (at the policy's temperature)."""
    if context.validation is None:
        raise ValueError(f"the {name} correction rule is fitted on validation frames (pass --val-dataset)")
    policy = context.loaded.policy
    edges, temperature = policy.bin_edges, policy.config.correction_temperature
    if name == "disagreement":
        return CorrectionRule(name, threshold=fit_disagreement_threshold(context.validation, edges, temperature))
    return CorrectionRule(name, gate=fit_gate(context.validation, edges, temperature))


def _improved(context: ArmContext) -> Arm:
    if context.improved is None:
        raise ValueError(f"the {IMPROVED} arm drives the rule chosen on the tune stream (pass --improved-correction)")
    return ARMS[context.improved].build(context)


ARMS: dict[str, ArmSpec] = {
    spec.name: spec
    for spec in (
        ArmSpec(
            "caril",
            "CARIL: regression corrected by the classifier's confidence (Algorithm 1, sampled as the paper's code)",
            lambda c: CarilArm(c.loaded, correction=True, mode="sampled", mc_passes=c.mc_passes),
        ),
        ArmSpec(
            "caril_expected",
            "CARIL with each case's expectation (bin centre in case 2, the regression in cases 3 and 4)",
            lambda c: CarilArm(c.loaded, correction=True, mode="expected", mc_passes=c.mc_passes),
        ),
        ArmSpec(
            "regression",
            "the same network's regression head alone (correction off); monitors the MC-dropout std",
            lambda c: CarilArm(c.loaded, correction=False, mc_passes=c.mc_passes, monitor_mc=True),
        ),
        ArmSpec(
            "caril_calibrated",
            "CARIL with the classifier's temperature fitted on the validation set (temperature scaling)",
            lambda c: CarilArm(c.loaded, correction=True, temperature=_needs_temperature(c), mc_passes=c.mc_passes),
            needs="validation",
        ),
        ArmSpec(
            "classification_only",
            "steering from the classification head alone: the expected bin centre",
            lambda c: CarilArm(c.loaded, correction=False, steer="class_expectation", mc_passes=c.mc_passes),
        ),
        ArmSpec(
            "caril_disagreement",
            "the class expectation where |regression - class centre| exceeds a threshold fitted on the validation "
            "frames, else the regression",
            lambda c: CarilArm(c.loaded, True, rule=_fitted_rule(c, "disagreement"), mc_passes=c.mc_passes),
            needs="validation",
        ),
        ArmSpec(
            "caril_blend",
            "max p x the class expectation + (1 - max p) x the regression (a confidence-weighted blend)",
            lambda c: CarilArm(c.loaded, True, rule=CorrectionRule("blend"), mc_passes=c.mc_passes),
        ),
        ArmSpec(
            "caril_learned_gate",
            "the head a logistic gate on (max p, entropy, disagreement), fitted on the validation frames, "
            "expects closer to the label",
            lambda c: CarilArm(c.loaded, True, rule=_fitted_rule(c, "learned_gate"), mc_passes=c.mc_passes),
            needs="validation",
        ),
        ArmSpec(
            IMPROVED,
            "the improved correction: the rule beyond Algorithm 1 chosen on the tune stream before this evaluation "
            "(--improved-correction; which one and how: results' improved_correction)",
            _improved,
            needs="improved",
        ),
        ArmSpec(
            "oracle_gate",
            "the head closer to the expert's steering at each state: the upper bound of a per-step choice "
            "(needs the expert: evaluation only)",
            lambda c: CarilArm(c.loaded, correction=False, steer="oracle_gate", mc_passes=c.mc_passes),
        ),
        ArmSpec(
            "mc_dropout",
            f"the mean regression of {MC_PASSES} MC-dropout passes of the same network",
            lambda c: McDropoutArm(c.loaded, c.mc_passes),
        ),
        ArmSpec(
            "ensemble",
            "the mean regression of every training run's network (one deep ensemble for all runs)",
            lambda c: EnsembleArm(c.runs),
            shared=True,
            needs="ensemble",
        ),
        ArmSpec(
            EXPERT,
            "the world's own controller at the visited states, without noise: the ceiling of a condition",
            lambda c: ExpertArm(),
            shared=True,
        ),
        ArmSpec(
            "regression_only",
            "a network trained with the classification loss weight 0 (its own training runs), regression",
            lambda c: CarilArm(c.baselines["regression_only"], correction=False, mc_passes=c.mc_passes),
            needs="regression_only",
        ),
    )
}


def _handover_spec(name: str) -> ArmSpec:
    """``handover:<score>:<rate>``: the regression arm (the ensemble for ``ensemble_std``) with the expert
    taking over above the score's threshold for the target ``rate`` on the validation frames."""
    try:
        _, score, rate_text = name.split(":")
        rate = float(rate_text)
    except ValueError:
        raise ValueError(f"a hand-over arm is named handover:<score>:<rate>, got {name!r}") from None
    if score not in HANDOVER_SCORES:
        raise ValueError(f"unknown hand-over score {score!r} in {name!r}; choose from {list(HANDOVER_SCORES)}")
    if not 0.0 < rate < 1.0:
        raise ValueError(f"the target intervention rate in {name!r} must be in (0, 1)")

    def build(c: ArmContext) -> Arm:
        if handover_base(score) == "ensemble":
            base = EnsembleArm(c.runs)
        else:
            base = CarilArm(c.loaded, False, mc_passes=c.mc_passes, monitor_mc=score == "mc_std")
        if score == RANDOM_SCORE:
            threshold = 1.0 - rate
        elif c.validation is None:
            raise ValueError(f"the {name} arm needs a validation set for its threshold (pass --val-dataset)")
        else:
            threshold = threshold_for_rate(c.validation[score], rate)
        return HandoverArm(base, score, threshold, c.hold)

    description = f"the expert drives (at least the hold time) when {score} exceeds its threshold for {rate:g}"
    needs = "ensemble" if score == "ensemble_std" else None if score == RANDOM_SCORE else "validation"
    return ArmSpec(name, description + " of the validation frames", build, shared=score == "ensemble_std", needs=needs)


def arm_spec(name: str) -> ArmSpec:
    """The entry of :data:`ARMS`, a hand-over arm ``handover:<score>:<rate>``, or else a LeRobot policy's arm
    (``--policy NAME=TRAIN_DIR``; :func:`check_arms` refuses a name that no such flag gives)."""
    if name in ARMS:
        return ARMS[name]
    if name.startswith(HANDOVER + ":"):
        return _handover_spec(name)
    return _lerobot_spec(name)


def _lerobot_spec(name: str) -> ArmSpec:
    """The arm of ``--policy NAME=TRAIN_DIR``: this run's LeRobot policy of that name."""

    def build(c: ArmContext) -> Arm:
        if name not in c.policies:
            raise ValueError(f"unknown arm {name!r}: no --policy {name}=TRAIN_DIR was given")
        return LerobotArm(c.policies[name], DIAGNOSTICS)

    return ArmSpec(name, f"a LeRobot policy checkpoint (--policy {name}=TRAIN_DIR, its own training runs)", build)


def check_arms(names: list[str], policies=()) -> list[ArmSpec]:
    """The arms ``names``; ``policies`` are the names of LeRobot policies' arms (``--policy``)."""
    if len(set(names)) != len(names):
        raise ValueError(f"an arm is named twice in {names}")
    for name in names:
        if name not in ARMS and not name.startswith(HANDOVER + ":") and name not in policies:
            raise ValueError(f"unknown arm {name!r}; choose from {list(ARMS)} or handover:<score>:<rate>")
    return [arm_spec(name) for name in names]


def aliased(by_arm: dict[str, Any]) -> dict[str, Any]:
    """``by_arm`` plus the old names (:data:`ALIASES`) of the arms it holds."""
    return by_arm | {alias: by_arm[arm] for alias, arm in ALIASES.items() if arm in by_arm}
