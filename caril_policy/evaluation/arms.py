"""Arms of the closed-loop experiment: a policy (a loaded checkpoint) plus how it acts.

An arm is one entry of :data:`ARMS`: a name, a sentence for the report, and a builder that turns a
:class:`LoadedPolicy` into an object with ``begin(stream_seeds)`` (a new batch of trials, one random
stream per trial) and ``act(observation, rows)`` (steer the active trials ``rows``; the observation
batch may hold padding after ``len(rows)`` rows, whose outputs are discarded and which must not draw
from any trial's stream; returns actions and the per-step diagnostics of :data:`DIAGNOSTICS` for
every row of the batch). The rollout, the metrics and the report
only ever see arm names; adding an arm is adding an entry here.

Arms never change a policy's config: they pass how to act with each ``select_action`` call.
"""

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from lerobot.policies.factory import make_pre_post_processors

from caril_policy.modeling_caril import CarilPolicy
from caril_policy.steering import to_action_units

# Per-step diagnostics every arm reports (NaN where an arm has none), in action units where steering.
DIAGNOSTICS = (
    "regression",
    "confidence",
    "entropy",
    "case",
    "class_bin",
    "regression_bin",
    "corrected",
    "policy_action",
)
# Names the results of the first caril-eval versions used for the CARIL pair; kept as aliases.
ALIASES = {"with_correction": "caril", "without_correction": "regression"}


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
    preprocessor, postprocessor = make_pre_post_processors(
        policy.config,
        pretrained_path=str(path),
        preprocessor_overrides={"device_processor": {"device": device}},
    )
    return LoadedPolicy(str(path), policy, preprocessor, postprocessor)


class Arm(Protocol):
    def begin(self, stream_seeds: list[int]) -> None: ...

    def act(self, observation: dict, rows: list[int]) -> tuple[np.ndarray, dict[str, np.ndarray]]: ...


class CarilArm:
    """The CARIL network acting with the correction on (``"sampled"`` or ``"expected"``) or off."""

    def __init__(self, loaded: LoadedPolicy, correction: bool, mode: str = "sampled"):
        self.loaded, self.correction, self.mode = loaded, correction, mode
        self.generators: list[torch.Generator] = []
        self.padding: torch.Generator | None = None

    def begin(self, stream_seeds: list[int]) -> None:
        self.loaded.policy.reset()
        device = self.loaded.policy.bin_edges.device
        self.generators = [torch.Generator(device=device).manual_seed(seed) for seed in stream_seeds]
        self.padding = torch.Generator(device=device).manual_seed(0)

    def act(self, observation: dict, rows: list[int]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        policy = self.loaded.policy
        batch = self.loaded.preprocessor(observation)
        generators = [self.generators[r] for r in rows]
        generators += [self.padding] * (len(batch[policy.image_key]) - len(rows))
        raw = policy.select_action(batch, correction=self.correction, mode=self.mode, generators=generators)
        action = self.loaded.postprocessor(raw).numpy()
        step, scale = policy.last_step, policy.config.steering_scale
        diagnostics = {
            "regression": to_action_units(step.regression, scale),
            "confidence": step.correction.confidence,
            "entropy": step.correction.entropy,
            "case": step.correction.case,
            "class_bin": step.correction.class_bin,
            "regression_bin": step.correction.regression_bin,
            "corrected": to_action_units(step.correction.steering, scale),
        }
        diagnostics = {key: value.cpu().numpy() for key, value in diagnostics.items()}
        return action, diagnostics | {"policy_action": action[:, 0]}


@dataclass(frozen=True)
class ArmSpec:
    name: str
    description: str
    build: Callable[[LoadedPolicy], Arm]


ARMS: dict[str, ArmSpec] = {
    spec.name: spec
    for spec in (
        ArmSpec(
            "caril",
            "CARIL: regression corrected by the classifier's confidence (Algorithm 1, sampled as the paper's code)",
            lambda loaded: CarilArm(loaded, correction=True, mode="sampled"),
        ),
        ArmSpec(
            "caril_expected",
            "CARIL with each case's expectation (bin centre in case 2, the regression in cases 3 and 4)",
            lambda loaded: CarilArm(loaded, correction=True, mode="expected"),
        ),
        ArmSpec(
            "regression",
            "the same network's regression head alone (correction off)",
            lambda loaded: CarilArm(loaded, correction=False),
        ),
    )
}
DEFAULT_ARMS = ("caril", "caril_expected", "regression")


def check_arms(names: list[str]) -> list[ArmSpec]:
    unknown = [name for name in names if name not in ARMS]
    if unknown:
        raise ValueError(f"unknown arm(s) {unknown}; choose from {list(ARMS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"an arm is named twice in {names}")
    return [ARMS[name] for name in names]


def aliased(by_arm: dict[str, Any]) -> dict[str, Any]:
    """``by_arm`` plus the old names (:data:`ALIASES`) of the arms it holds."""
    return by_arm | {alias: by_arm[arm] for alias, arm in ALIASES.items() if arm in by_arm}
