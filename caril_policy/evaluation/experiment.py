"""The paper's closed-loop protocol: for each checkpoint, condition and route, seeded trials with the
correction on and off (the same seeds for both), per-trial logs and metrics, and their summaries."""

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from lerobot.policies.factory import make_pre_post_processors
from tqdm import tqdm

from caril_policy.evaluation.conditions import Condition
from caril_policy.evaluation.rollout import Trial, run_trials
from caril_policy.evaluation.route_metrics import SHAPE_METRICS, driving_metrics, route_similarity, trim_at_goal
from caril_policy.modeling_caril import CarilPolicy
from caril_policy.sim import CarilDrivingEnv

MODES = {False: "without_correction", True: "with_correction"}
DRIVING_METRICS = (
    "mean_abs_lateral",
    "max_abs_lateral",
    "departure",
    "completion",
    "steering_change",
    "case1_share",
    "case2_share",
    "case3_share",
    "case4_share",
)


@dataclass(frozen=True)
class RouteTrials:
    """The trials of one (condition, route, mode) with the route they drove: its reference centre line
    and lane width."""

    trials: list[Trial]
    reference: np.ndarray
    lane_width: float


@dataclass(frozen=True)
class Protocol:
    """What to run: the test world (env keyword arguments), routes, trials per route and their seeds."""

    world: dict
    routes: tuple[str, ...]
    trials: int
    seed: int
    conditions: tuple[Condition, ...]
    n_points: int

    @property
    def seeds(self) -> list[int]:
        return [self.seed + i for i in range(self.trials)]


def load_checkpoint(path: str | Path, device: str = "cpu"):
    """A trained policy and its LeRobot processors from a ``pretrained_model`` directory or Hub repo."""
    policy = CarilPolicy.from_pretrained(path)
    policy.to(device)
    preprocessor, postprocessor = make_pre_post_processors(
        policy.config,
        pretrained_path=str(path),
        preprocessor_overrides={"device_processor": {"device": device}},
    )
    return policy, preprocessor, postprocessor


def trial_metrics(trial: Trial, reference: np.ndarray, route_length: float, n_points: int) -> dict:
    """Shape metrics of the goal-trimmed trajectory and the driving metrics of one trial."""
    steps = trial.steps
    trajectory = trim_at_goal(trial.trajectory(), trial.progress(), route_length)
    completed = trial.goal_reached and not trial.off_road
    return {
        **route_similarity(trajectory, reference, n_points),
        **driving_metrics(
            steps["lateral_offset"].to_numpy(),
            steps["applied_action"].to_numpy(),
            steps["case"].to_numpy(),
            trial.off_road,
            min(trial.final_progress / route_length, 1.0),
        ),
        "completed": completed,
        "steps": len(steps),
    }


def run_checkpoint(name: str, loaded: tuple, protocol: Protocol, logs_dir: Path):
    """All trials of one loaded checkpoint (policy, preprocessor, postprocessor): a row of metrics per
    trial, and the trials for the figures."""
    policy, preprocessor, postprocessor = loaded
    rows, trials = [], {}
    jobs = [(c, r, m) for c in protocol.conditions for r in protocol.routes for m in MODES]
    for condition, route, correction in tqdm(jobs, desc=f"closed loop {name}", unit="batch"):
        world = {**protocol.world, **condition.env_overrides, "route": route}
        reference_env = CarilDrivingEnv(**world)
        reference, length = reference_env.reference_path(), reference_env.route_length
        batch = run_trials(
            policy,
            preprocessor,
            postprocessor,
            lambda world=world: CarilDrivingEnv(**world),
            protocol.seeds,
            correction,
            record_frames_of=protocol.seed if correction else None,
        )
        mode = MODES[correction]
        for trial in batch:
            log = logs_dir / name / condition.name / route / f"{mode}-seed{trial.seed}.csv"
            log.parent.mkdir(parents=True, exist_ok=True)
            trial.steps.to_csv(log, index=False)
            metrics = trial_metrics(trial, reference, length, protocol.n_points)
            final = {"final_x": trial.final_position[0], "final_y": trial.final_position[1]}
            rows.append(
                {"checkpoint": name, "condition": condition.name, "route": route, "mode": mode, "seed": trial.seed}
                | metrics
                | final
                | {"final_progress": trial.final_progress, "final_lateral_offset": trial.final_lateral_offset}
                | {"log": log.relative_to(logs_dir.parent).as_posix()}  # relative to the output directory
            )
        trials[(condition.name, route, mode)] = RouteTrials(batch, reference, reference_env.route.lane_width)
    return rows, trials


def _mean_std(values: pd.Series, prefix: str) -> dict:
    values = values.dropna()
    if values.empty:
        return {f"{prefix}_mean": None, f"{prefix}_std": None}
    return {f"{prefix}_mean": float(values.mean()), f"{prefix}_std": float(values.std(ddof=0))}


def summarize(runs: pd.DataFrame) -> dict:
    """Mean and std (population) of every metric; shape metrics also over completed runs only."""
    summary = {
        "n_runs": len(runs),
        "n_completed": int(runs["completed"].sum()),
        "departures": int(runs["departure"].sum()),
    }
    for metric in (*SHAPE_METRICS, *DRIVING_METRICS):
        summary |= _mean_std(runs[metric], metric)
    completed = runs[runs["completed"]]
    for metric in SHAPE_METRICS:
        summary |= _mean_std(completed[metric], f"{metric}_completed")
    return summary


def paired_outcomes(runs: pd.DataFrame) -> dict:
    """Per seed and route: runs the correction rescued (departure without, none with) and runs it lost."""
    table = runs.pivot_table(index=["route", "seed"], columns="mode", values="departure", aggfunc="first")
    without, with_ = table[MODES[False]].astype(bool), table[MODES[True]].astype(bool)
    return {
        "rescued": int((without & ~with_).sum()),
        "lost": int((~without & with_).sum()),
        "both_departed": int((without & with_).sum()),
        "neither_departed": int((~without & ~with_).sum()),
    }


def condition_results(runs: pd.DataFrame) -> dict:
    """``routes.<route>.<mode>.<metric>_mean|_std``, ``overall.<mode>...`` and the paired outcomes."""
    return {
        "routes": {
            route: {mode: summarize(group[group["mode"] == mode]) for mode in MODES.values()}
            for route, group in runs.groupby("route", sort=False)
        },
        "overall": {mode: summarize(runs[runs["mode"] == mode]) for mode in MODES.values()},
        "paired": paired_outcomes(runs),
    }
