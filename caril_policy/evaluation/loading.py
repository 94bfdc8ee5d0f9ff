"""Stage 1 of caril-eval, load runs: every run's (and regression-only run's) checkpoint of every label,
with its LeRobot processors."""

from caril_policy.evaluation.closed_loop.arms import load_policy
from caril_policy.evaluation.state import CheckpointEvaluation, Evaluation


def load_runs(evaluation: Evaluation) -> None:
    plan = evaluation.plan
    for label in plan.labels:
        checkpoint = CheckpointEvaluation(label, keep=label == plan.labels[-1])
        checkpoint.loaded = {run: load_policy(paths[label], plan.device) for run, paths in plan.runs.items()}
        checkpoint.baselines = {run: load_policy(paths[label], plan.device) for run, paths in plan.baselines.items()}
        evaluation.checkpoints[label] = checkpoint
