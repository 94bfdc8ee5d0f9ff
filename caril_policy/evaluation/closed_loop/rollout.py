"""Closed-loop trials: a batch of scenarios driven by one arm, one env per scenario.

Observations go through LeRobot's own path (``preprocess_observation`` -> the arm's policy
preprocessor -> ``select_action`` -> postprocessor), exactly as in ``lerobot-eval``; the per-step
diagnostics are what the arm decided with, never recomputed. Each trial's random draws come from its
scenario (spawn, disturbance: the env's reset seed) and its own stream seed (the sampled correction),
so a trial gives the same log alone or in a batch of any size (the policy always sees batches of
``CHUNK`` observations, padded).
"""

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from lerobot.envs.utils import preprocess_observation

from caril_policy.evaluation.closed_loop.arms import DIAGNOSTICS, Arm
from caril_policy.sim import CarilDrivingEnv, Scenario, World

# Per-step columns of a trial log; the state columns describe the car when the action was chosen (the
# state after the last step is in caril-eval's trials.csv: final_x, final_y, final_progress,
# final_lateral_offset).
CHUNK = 8  # observations per policy call (see _act_in_chunks): small, so few padded rows are computed
# expert_steering: the expert's action at the visited state (action units, as the training labels), and each
# head's (and the action's) error against it, so per-step analysis needs no rerun.
ERRORS = {"regression_error": "regression", "class_error": "class_expectation", "action_error": "policy_action"}
EXPERT_COLUMNS = ("expert_steering", *ERRORS)
STEP_COLUMNS = (
    "step",
    "x",
    "y",
    "heading",
    "lateral_offset",
    "progress",
    *DIAGNOSTICS,
    *EXPERT_COLUMNS,
    "applied_action",
)


@dataclass
class Trial:
    """One episode: its scenario and outcome, the per-step log, the final state and (optionally) its frames."""

    scenario: Scenario
    steps: pd.DataFrame
    final_position: np.ndarray
    final_progress: float
    final_lateral_offset: float
    goal_reached: bool
    off_road: bool
    route_length: float
    frames: list[np.ndarray] = field(default_factory=list, repr=False)

    @property
    def seed(self) -> int:
        return self.scenario.seed

    def trajectory(self) -> np.ndarray:
        """(T + 1, 2) positions from the spawn to the final state."""
        return np.vstack([self.steps[["x", "y"]].to_numpy(), self.final_position])

    def progress(self) -> np.ndarray:
        """(T + 1,) route progress from the spawn to the final state."""
        return np.append(self.steps["progress"].to_numpy(), self.final_progress)

    def lateral_offset(self) -> np.ndarray:
        """(T + 1,) lateral offsets from the spawn to the final state."""
        return np.append(self.steps["lateral_offset"].to_numpy(), self.final_lateral_offset)


def _error(diagnostics: dict, key: str, row: int, expert: float) -> float:
    """A diagnostic's error against the expert's action; NaN for an arm without that diagnostic."""
    values = diagnostics.get(key)
    return np.nan if values is None else float(values[row]) - expert


def _act_in_chunks(arm: Arm, images: list[np.ndarray], expert: list[float], camera: str, rows: list[int]):
    """``arm.act`` on chunks of exactly ``CHUNK`` images (the last one padded with copies of its first
    image): a network's output for a row can change in the last bits with the batch size on CPU, so a
    fixed size makes each trial's result independent of how many others run beside it."""
    actions, diagnostics = [], []
    for start in range(0, len(rows), CHUNK):
        chunk, pad = images[start : start + CHUNK], CHUNK - len(images[start : start + CHUNK])
        pixels = np.stack(chunk + [chunk[0]] * pad)
        labels = np.array(expert[start : start + CHUNK] + [0.0] * pad, dtype=np.float32)
        observation = preprocess_observation({"pixels": {camera: pixels}})
        action, diagnostic = arm.act(observation, rows[start : start + CHUNK], labels)
        actions.append(action[: len(chunk)])
        diagnostics.append({key: value[: len(chunk)] for key, value in diagnostic.items()})
    return np.concatenate(actions), {key: np.concatenate([d[key] for d in diagnostics]) for key in diagnostics[0]}


def run_trials(
    arm: Arm,
    scenarios: list[Scenario],
    world: World,
    stream_seeds: list[int],
    record_frames_of: int | None = None,
    on_step=None,
) -> list[Trial]:
    """Drive every scenario in ``world`` with ``arm``, all in one batch; ``stream_seeds[i]`` seeds the
    arm's random stream of trial i. ``record_frames_of`` keeps the camera frames of that trial index;
    ``on_step(i, image, info, record)`` sees every step of trial i: the camera image and env info the
    action was chosen from, and the step's log record."""
    if len(stream_seeds) != len(scenarios):
        raise ValueError(f"need one stream seed per scenario, got {len(stream_seeds)} for {len(scenarios)}")
    envs = [CarilDrivingEnv(route=scenario.route, world=world) for scenario in scenarios]
    arm.begin(list(stream_seeds))
    camera = world.camera
    observations, infos = zip(*(env.reset(seed=s.seed) for env, s in zip(envs, scenarios, strict=True)), strict=True)
    observations, infos = list(observations), list(infos)
    logs: list[list[dict]] = [[] for _ in scenarios]
    frames: list[np.ndarray] = []
    active = list(range(len(scenarios)))
    while active:
        if record_frames_of in active:
            frames.append(observations[record_frames_of]["pixels"][camera])
        images = [observations[i]["pixels"][camera] for i in active]
        expert = [float(infos[i]["expert_action"]) for i in active]
        action, diagnostics = _act_in_chunks(arm, images, expert, camera, active)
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
                **{key: values[row] for key, values in diagnostics.items()},
                "expert_steering": expert[row],
                **{error: _error(diagnostics, key, row, expert[row]) for error, key in ERRORS.items()},
            }
            observations[i], _, terminated, truncated, infos[i] = envs[i].step(action[row])
            record["applied_action"] = infos[i]["applied_action"]
            logs[i].append(record)
            if on_step is not None:
                on_step(i, images[row], info, record)
            if not (terminated or truncated):
                still_active.append(i)
        active = still_active
    for env in envs:
        env.close()
    return [
        Trial(
            scenario=scenario,
            steps=pd.DataFrame(log, columns=STEP_COLUMNS),
            final_position=np.asarray(info["position"]),
            final_progress=float(info["progress"]),
            final_lateral_offset=float(info["lateral_offset"]),
            goal_reached=bool(info["goal_reached"]),
            off_road=bool(info["off_road"]),
            route_length=env.route_length,
            frames=frames if i == record_frames_of else [],
        )
        for i, (scenario, log, info, env) in enumerate(zip(scenarios, logs, infos, envs, strict=True))
    ]
