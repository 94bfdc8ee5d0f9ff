"""What the stages of a caril-eval run have produced so far: each stage reads the fields of the stages
before it and fills in its own (:data:`caril_policy.evaluation.pipeline.STAGES` says the order)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from caril_policy.evaluation.closed_loop.arms import ArmContext, LoadedPolicy
from caril_policy.evaluation.closed_loop.lerobot_arm import LoadedLerobotPolicy
from caril_policy.evaluation.closed_loop.rollout import Trial
from caril_policy.evaluation.plan import EvalPlan


@dataclass
class CheckpointEvaluation:
    """One checkpoint label of every training run."""

    label: str
    keep: bool  # keep the first run's trials for the figures (the final checkpoint)
    # load runs
    loaded: dict[str, LoadedPolicy] = field(default_factory=dict)  # run -> its checkpoint with this label
    baselines: dict[str, LoadedPolicy] = field(default_factory=dict)  # run -> its regression-only checkpoint
    policies: dict[str, dict[str, LoadedLerobotPolicy]] = field(default_factory=dict)  # run -> --policy NAME -> it
    # offline predictions and quality
    frames: dict[str, dict[str, dict]] = field(default_factory=dict)  # run -> offline set -> per-frame values
    validation: dict[str, dict] | None = None  # run -> per-frame values on the validation set
    quality: dict = field(default_factory=dict)  # calibration, uncertainty, temperature
    classification: dict[str, dict] = field(default_factory=dict)  # run -> the classification report
    # arm contexts
    contexts: dict[str, ArmContext] = field(default_factory=dict)
    # closed-loop jobs
    rows: pd.DataFrame | None = None  # one row of metrics per trial
    steps: list[pd.DataFrame] = field(default_factory=list)  # per-step scores of every trial
    kept: dict[tuple[str, str], list[Trial]] = field(default_factory=dict)  # (condition, arm) -> trials
    # statistics
    results: dict = field(default_factory=dict)  # this checkpoint's part of results.json

    @property
    def tau(self) -> float:
        return next(iter(self.loaded.values())).policy.config.correction_tau


@dataclass
class Evaluation:
    """A caril-eval run in progress, written under ``output`` (the staging directory)."""

    plan: EvalPlan
    output: Path
    checkpoints: dict[str, CheckpointEvaluation] = field(default_factory=dict)  # label -> its evaluation
    results: dict | None = None  # results.json
    figures: dict[str, Path] = field(default_factory=dict)
