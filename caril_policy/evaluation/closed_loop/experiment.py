"""The closed-loop experiment: training runs x checkpoints x conditions x arms x scenarios, paired.

For each training run and checkpoint, every arm drives every condition's scenarios (the same
scenarios, spawns and disturbances for every arm and run); each trial gives a row of metrics. The
summaries are keyed by arm name and come with intervals (see :mod:`caril_policy.evaluation.analysis.statistics`).
"""

import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from caril_policy.evaluation.analysis.handover_area import SUMMARY, handover_summaries
from caril_policy.evaluation.analysis.statistics import (
    exact_mcnemar,
    hierarchical_bootstrap,
    paired_departures,
    run_aware_p,
    wilson_interval,
)
from caril_policy.evaluation.closed_loop.arms import HANDOVER, SHARED_RUN, ArmContext, aliased, arm_spec
from caril_policy.evaluation.closed_loop.conditions import Condition
from caril_policy.evaluation.closed_loop.handover import RANDOM_SCORE, handover_metrics, logged_score
from caril_policy.evaluation.closed_loop.rollout import EXPERT_COLUMNS, Trial, run_trials
from caril_policy.evaluation.closed_loop.route_metrics import (
    SHAPE_METRICS,
    driving_metrics,
    route_similarity,
    trim_at_goal,
)
from caril_policy.sim import Scenario, World, route_from_spec
from caril_policy.uncertainty import SCORES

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
HANDOVER_METRICS = ("interventions_per_km", "expert_share", "time_between_interventions")
# Means with intervals per arm and condition (shape metrics also over completed trials only).
INTERVAL_METRICS = ("completion", "mean_abs_lateral", *SHAPE_METRICS, *HANDOVER_METRICS)


@dataclass(frozen=True)
class Protocol:
    """What to run: the world the policies were trained in, arms, conditions and their scenarios."""

    world: World
    arms: tuple[str, ...]
    conditions: tuple[Condition, ...]
    scenarios: int  # per condition of a scenario distribution
    seed: int
    paper_town: str
    paper_trials: int
    n_points: int
    arm_conditions: dict[str, tuple[str, ...]] | None = None  # conditions an arm runs in (default: all)
    stream: str = "eval"  # the scenario stream: "tune" to choose before the evaluation (sim.scenarios.STREAMS)

    def runs_in(self, arm: str, condition: Condition) -> bool:
        return (
            self.arm_conditions is None or arm not in self.arm_conditions or condition.name in self.arm_conditions[arm]
        )

    def condition_scenarios(self, condition: Condition) -> list[Scenario]:
        return condition.scenarios(self.scenarios, self.seed, self.paper_town, self.paper_trials, self.stream)


def stream_seed(scenario: Scenario, arm: str, run: int) -> int:
    """The seed of a trial's own random stream, from its scenario, arm and training run."""
    words = [scenario.seed, scenario.index, zlib.crc32(scenario.suite.encode()), zlib.crc32(arm.encode()), run]
    return int(np.random.SeedSequence(words).generate_state(1, dtype=np.uint32)[0])


def trial_metrics(trial: Trial, n_points: int, fps: int) -> dict:
    """Shape metrics of the goal-trimmed trajectory, the driving and the hand-over metrics of one trial."""
    steps = trial.steps
    reference = trial_reference(trial)
    trajectory = trim_at_goal(trial.trajectory(), trial.progress(), trial.route_length)
    return {
        **route_similarity(trajectory, reference, n_points),
        **driving_metrics(
            steps["lateral_offset"].to_numpy(),
            steps["applied_action"].to_numpy(),
            steps["case"].to_numpy(),
            trial.off_road,
            min(trial.final_progress / trial.route_length, 1.0),
        ),
        **handover_metrics(steps["expert_driving"].to_numpy(), trial.progress(), fps),
        "completed": trial.goal_reached and not trial.off_road,
        "steps": len(steps),
    }


def trial_reference(trial: Trial) -> np.ndarray:
    """The lane centre line of the trial's road, from the spawn to the goal."""
    return route_from_spec(trial.scenario.route).centre_line


def run_arm(
    run: tuple[int, str],
    checkpoint: str,
    arm_name: str,
    context: ArmContext,
    protocol: Protocol,
    logs_dir: Path,
    keep: bool,
) -> tuple[list[dict], list[pd.DataFrame], dict]:
    """One arm on every condition for one training run (index, name) and checkpoint: a row of metrics
    per trial, the per-step scores of every trial (for failure prediction), and (``keep``) the trials
    per (condition, arm) for the figures."""
    run_index, run_name = run
    rows, steps, kept = [], [], {}
    for condition in (c for c in protocol.conditions if protocol.runs_in(arm_name, c)):
        scenarios = protocol.condition_scenarios(condition)
        seeds = [stream_seed(s, arm_name, run_index) for s in scenarios]
        arm = arm_spec(arm_name).build(context)
        world = condition.world(protocol.world)
        trials = run_trials(arm, scenarios, world, seeds, record_frames_of=0 if keep else None)
        for trial, seed in zip(trials, seeds, strict=True):
            scenario = trial.scenario
            log = logs_dir / run_name / checkpoint / condition.name / arm_name / f"{scenario.key}.csv"
            log.parent.mkdir(parents=True, exist_ok=True)
            trial.steps.to_csv(log, index=False)
            key = {"run": run_name, "condition": condition.name, "arm": arm_name, "scenario": scenario.key}
            rows.append(
                key
                | {
                    "run_index": run_index,
                    "checkpoint": checkpoint,
                    "suite": scenario.suite,
                    "route": scenario.route.name,
                    "route_type": scenario.route_type,
                    "lane_width": scenario.route.lane_width,
                    "seed": scenario.seed,
                    "stream_seed": seed,
                }
                | trial_metrics(trial, protocol.n_points, world.policy_frequency)
                | {"final_x": trial.final_position[0], "final_y": trial.final_position[1]}
                | {"final_progress": trial.final_progress, "final_lateral_offset": trial.final_lateral_offset}
                | {"log": log.relative_to(logs_dir.parent).as_posix()}  # relative to the output directory
            )
            steps.append(step_scores(trial, key | {"checkpoint": checkpoint}, world.policy_frequency))
        if keep:
            kept[(condition.name, arm_name)] = trials
    return rows, steps, kept


def step_scores(trial: Trial, key: dict, fps: int) -> pd.DataFrame:
    """The trial's uncertainty scores per step with the steps left until it departed (inf: never), and what the
    explanation reads (:mod:`caril_policy.evaluation.analysis.explain`): Algorithm 1's case, the expert's
    steering and each head's error against it."""
    log = trial.steps
    scores = {name: logged_score(log, name).to_numpy() for name in SCORES}
    left = (len(log) - log["step"].to_numpy()) if trial.off_road else np.full(len(log), np.inf)
    scores = {name: values for name, values in scores.items() if not np.isnan(values).all()}  # the arm's own
    logged = {column: log[column].to_numpy(dtype=float) for column in ("case", *EXPERT_COLUMNS)}
    return pd.DataFrame(
        {**key, "step": log["step"].to_numpy(), "steps_to_departure": left, "fps": fps, **scores, **logged}
    )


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


def arm_statistics(trials: pd.DataFrame) -> dict:
    """One arm in one condition: the departure rate with its Wilson interval, and the means of
    :data:`INTERVAL_METRICS` with hierarchical bootstrap intervals (runs, then scenarios)."""
    departures, n = int(trials["departure"].sum()), len(trials)
    result = {
        "n_trials": n,
        "n_training_runs": int(trials["run"].nunique()),
        "n_scenarios": int(trials["scenario"].nunique()),
        "departures": departures,
        "departure_rate": departures / n if n else None,
        "ci95": wilson_interval(departures, n),
        "n_completed": int(trials["completed"].sum()),
    }
    for metric in INTERVAL_METRICS:
        result[metric] = hierarchical_bootstrap(trials, metric)
    completed = trials.assign(**{m: trials[m].where(trials["completed"]) for m in SHAPE_METRICS})
    for metric in SHAPE_METRICS:
        result[f"{metric}_completed"] = hierarchical_bootstrap(completed, metric)
    return result


def run_differences(trials: pd.DataFrame, a: str, b: str) -> dict[str, float]:
    """``run -> departure rate of a - departure rate of b`` on the same scenarios; against an arm shared by
    all runs (driven once), each run of the other arm against the shared arm's rate."""
    rates = {arm: trials[trials["arm"] == arm].groupby("run")["departure"].mean() for arm in (a, b)}
    left, right = rates[a], rates[b]
    if list(left.index) == [SHARED_RUN] and list(right.index) != [SHARED_RUN]:
        return {run: float(left.iloc[0] - rate) for run, rate in right.items()}
    if list(right.index) == [SHARED_RUN]:
        return {run: float(rate - right.iloc[0]) for run, rate in left.items()}
    return {run: float(left[run] - right[run]) for run in left.index if run in right.index}


def run_aware(trials: pd.DataFrame, a: str, b: str) -> dict:
    """The per-run differences of a - b in departure rate and the run-aware p over them."""
    differences = run_differences(trials, a, b)
    n_units = int(trials["scenario"].nunique())
    return {
        "run_differences": differences,
        "n_training_runs": len(differences),
        "run_p": run_aware_p(list(differences.values()), n_units),
    }


def paired_arms(trials: pd.DataFrame, a: str, b: str) -> dict:
    """Arm ``a`` against arm ``b`` on the same (run, scenario) pairs: rescued / lost departures with
    McNemar's p (pooled, descriptive), the run-aware p (:func:`run_aware`), and the paired differences
    (a - b) in departure rate and Fréchet with their two-level bootstrap intervals (runs, then scenarios).

    When one arm is shared by all runs (driven once, e.g. the ensemble), the pairs are the scenarios:
    each arm's departures and Fréchet are averaged over its runs per scenario, ``rescued`` / ``lost``
    count the scenarios where b / a departs more often, and McNemar's binomial becomes the sign test."""
    left, right = trials[trials["arm"] == a], trials[trials["arm"] == b]
    if left["run"].nunique() != right["run"].nunique() or set(left["run"]) != set(right["run"]):
        left, right = (side.groupby("scenario")[["departure", "frechet"]].mean() for side in (left, right))
        right = right.reindex(left.index)
        rescued, lost = (
            int((right["departure"] > left["departure"]).sum()),
            int((left["departure"] > right["departure"]).sum()),
        )
        difference = (left - right).reset_index().assign(run="all")
        outcome = {
            "unit": "scenario",
            "n_pairs": len(left),
            "rescued": rescued,
            "lost": lost,
            "ties": len(left) - rescued - lost,
            "mcnemar_p": exact_mcnemar(rescued, lost),
        }
        return outcome | _differences(difference) | run_aware(trials, a, b)
    index = ["run", "scenario"]
    left, right = left.set_index(index).sort_index(), right.set_index(index).sort_index()
    outcome = {"unit": "run x scenario"} | paired_departures(left["departure"], right["departure"].reindex(left.index))
    columns = ["departure", "frechet"]
    difference = (left[columns].astype(float) - right[columns].astype(float).reindex(left.index)).reset_index()
    return outcome | _differences(difference) | run_aware(trials, a, b)


def _differences(difference: pd.DataFrame) -> dict:
    """The paired Fréchet and departure-rate differences (columns of ``difference``) with intervals."""
    return {
        "frechet_difference": hierarchical_bootstrap(difference, "frechet"),
        "departure_difference": hierarchical_bootstrap(difference, "departure"),
    }


def per_run(trials: pd.DataFrame) -> dict:
    """``run -> arm -> {departures, n_trials, departure_rate, frechet_mean, completion_mean}``."""
    table = {}
    for (run, arm), group in trials.groupby(["run", "arm"], sort=True):
        table.setdefault(run, {})[arm] = {
            "departures": int(group["departure"].sum()),
            "n_trials": len(group),
            "departure_rate": float(group["departure"].mean()),
            "frechet_mean": float(group["frechet"].mean()),
            "completion_mean": float(group["completion"].mean()),
        }
    return table


def compared(a: str, b: str) -> bool:
    """Which pairs of arms are compared: all but hand-over arms, which are compared with the regression
    arm they fall back from and with the random hand-over at the same rate."""
    handover = [name.split(":") for name in (a, b) if name.startswith(HANDOVER + ":")]
    if not handover:
        return True
    if len(handover) == 1:
        return "regression" in (a, b)
    (_, score_a, rate_a), (_, score_b, rate_b) = handover
    return rate_a == rate_b and RANDOM_SCORE in (score_a, score_b)


def handover_curves(by_arm: dict[str, dict], trials: pd.DataFrame) -> dict:
    """``score -> rate -> {interventions_per_km, expert_share, departure_rate, ci95, ...}`` of the
    hand-over arms of one condition, and ``score -> summary -> {area, ci95, ...}`` (the area under the
    curve: :mod:`caril_policy.evaluation.analysis.handover_area`)."""
    curves: dict = {}
    for name, stats in by_arm.items():
        if name.startswith(HANDOVER + ":"):
            _, score, rate = name.split(":")
            keys = ("departure_rate", "ci95", "departures", "n_trials", *HANDOVER_METRICS)
            curves.setdefault(score, {})[rate] = {key: stats[key] for key in keys}
    for score, summary in handover_summaries(trials, curves, by_arm).items():
        curves[score][SUMMARY] = summary
    return curves


def condition_results(trials: pd.DataFrame, arms: tuple[str, ...], condition: Condition) -> dict:
    """Everything about one condition of one checkpoint: per arm (with intervals and old-style
    summaries per route type), the compared pairs of arms, every training run and the hand-over curves."""
    arms = tuple(arm for arm in arms if (trials["arm"] == arm).any())
    by_arm = {arm: trials[trials["arm"] == arm] for arm in arms}
    paired = {
        f"{a}__vs__{b}": paired_arms(trials, a, b) for i, a in enumerate(arms) for b in arms[i + 1 :] if compared(a, b)
    }
    legacy = paired.get("caril__vs__regression")
    statistics = {arm: arm_statistics(group) for arm, group in by_arm.items()}
    return {
        "description": condition.description,
        "suite": condition.suite,
        "n_scenarios": int(trials["scenario"].nunique()),
        "n_training_runs": int(trials.loc[trials["run"] != SHARED_RUN, "run"].nunique()),
        "arms": statistics,
        "routes": {
            route: aliased({arm: summarize(group[group["arm"] == arm]) for arm in arms})
            for route, group in trials.groupby("route_type", sort=False)
        },
        "overall": aliased({arm: summarize(group) for arm, group in by_arm.items()}),
        "paired": paired
        | ({k: legacy[k] for k in ("rescued", "lost", "both_departed", "neither_departed")} if legacy else {}),
        "runs": per_run(trials),
        "handover": handover_curves(statistics, trials),
    }
