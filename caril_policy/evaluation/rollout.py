"""Closed-loop trials: a batch of seeded episodes of one route driven by a CARIL policy.

Observations go through LeRobot's own path (``preprocess_observation`` -> policy preprocessor ->
``select_action`` -> postprocessor), exactly as in ``lerobot-eval``; the per-step diagnostics are the
policy's ``last_step`` (see :class:`~caril_policy.modeling_caril.CarilStep`), never recomputed.
"""

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from lerobot.envs.utils import preprocess_observation

from caril_policy.modeling_caril import CarilPolicy
from caril_policy.steering import to_action_units

# Per-step columns of a trial log; the state columns describe the car when the action was chosen (the
# state after the last step is in caril-eval's trials.csv: final_x, final_y, final_progress,
# final_lateral_offset).
STEP_COLUMNS = (
    "step",
    "x",
    "y",
    "heading",
    "lateral_offset",
    "progress",
    "regression",
    "confidence",
    "entropy",
    "case",
    "class_bin",
    "regression_bin",
    "corrected",
    "policy_action",
    "applied_action",
)


@dataclass
class Trial:
    """One episode: its seed and outcome, the per-step log, the final state and (optionally) its frames."""

    seed: int
    correction: bool
    steps: pd.DataFrame
    final_position: np.ndarray
    final_progress: float
    final_lateral_offset: float
    goal_reached: bool
    off_road: bool
    frames: list[np.ndarray] = field(default_factory=list, repr=False)

    def trajectory(self) -> np.ndarray:
        """(T + 1, 2) positions from the spawn to the final state."""
        return np.vstack([self.steps[["x", "y"]].to_numpy(), self.final_position])

    def progress(self) -> np.ndarray:
        """(T + 1,) route progress from the spawn to the final state."""
        return np.append(self.steps["progress"].to_numpy(), self.final_progress)

    def lateral_offset(self) -> np.ndarray:
        """(T + 1,) lateral offsets from the spawn to the final state."""
        return np.append(self.steps["lateral_offset"].to_numpy(), self.final_lateral_offset)


def run_trials(
    policy: CarilPolicy,
    preprocessor,
    postprocessor,
    make_env,
    seeds: list[int],
    correction: bool,
    record_frames_of: int | None = None,
) -> list[Trial]:
    """Drive one episode per seed, all in one batch, with the correction on or off.

    ``make_env()`` builds a fresh :class:`CarilDrivingEnv`; the same seeds give the same spawn offsets
    and disturbance sequences whatever the mode. ``record_frames_of`` keeps the camera frames of the
    trial with that seed.
    """
    enabled = policy.config.correction_enabled
    policy.config.correction_enabled = correction
    try:
        return _drive(
            policy, preprocessor, postprocessor, [make_env() for _ in seeds], seeds, correction, record_frames_of
        )
    finally:
        policy.config.correction_enabled = enabled


def _drive(policy, preprocessor, postprocessor, envs, seeds, correction, record_frames_of) -> list[Trial]:
    policy.reset()
    camera = envs[0].camera_name
    observations, infos = zip(*(env.reset(seed=seed) for env, seed in zip(envs, seeds, strict=True)), strict=True)
    observations, infos = list(observations), list(infos)
    logs: list[list[dict]] = [[] for _ in seeds]
    frames: list[np.ndarray] = []
    active = list(range(len(seeds)))
    while active:
        pixels = np.stack([observations[i]["pixels"][camera] for i in active])
        if record_frames_of in seeds and seeds.index(record_frames_of) in active:
            frames.append(observations[seeds.index(record_frames_of)]["pixels"][camera])
        batch = preprocessor(preprocess_observation({"pixels": {camera: pixels}}))
        action = postprocessor(policy.select_action(batch)).numpy()
        step = policy.last_step
        corrected = to_action_units(step.correction.steering, policy.config.steering_scale).cpu().numpy()
        regression = to_action_units(step.regression, policy.config.steering_scale).cpu().numpy()
        diagnostics = {
            "confidence": step.correction.confidence.cpu().numpy(),
            "entropy": step.correction.entropy.cpu().numpy(),
            "case": step.correction.case.cpu().numpy(),
            "class_bin": step.correction.class_bin.cpu().numpy(),
            "regression_bin": step.correction.regression_bin.cpu().numpy(),
        }
        still_active = []
        for row, i in enumerate(active):
            info = infos[i]
            record = {
                "step": len(logs[i]),
                "x": info["position"][0],
                "y": info["position"][1],
                "heading": info["heading"],
                "lateral_offset": info["lateral_offset"],
                "progress": info["progress"],
                "regression": regression[row],
                **{key: values[row] for key, values in diagnostics.items()},
                "corrected": corrected[row],
                "policy_action": action[row, 0],
            }
            observations[i], _, terminated, truncated, infos[i] = envs[i].step(action[row])
            record["applied_action"] = infos[i]["applied_action"]
            logs[i].append(record)
            if not (terminated or truncated):
                still_active.append(i)
        active = still_active
    for env in envs:
        env.close()
    return [
        Trial(
            seed=seed,
            correction=correction,
            steps=pd.DataFrame(log, columns=STEP_COLUMNS),
            final_position=np.asarray(info["position"]),
            final_progress=float(info["progress"]),
            final_lateral_offset=float(info["lateral_offset"]),
            goal_reached=bool(info["goal_reached"]),
            off_road=bool(info["off_road"]),
            frames=frames if seed == record_frames_of else [],
        )
        for seed, log, info in zip(seeds, logs, infos, strict=True)
    ]
