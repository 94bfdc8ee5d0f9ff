"""Stage 1 of caril-eval, load runs: every run's (and regression-only run's) checkpoint of every label, and
every ``--policy`` run's last checkpoint, with their LeRobot processors."""

from caril_policy.evaluation.closed_loop.arms import load_policy
from caril_policy.evaluation.closed_loop.lerobot_arm import load_lerobot_policy
from caril_policy.evaluation.state import CheckpointEvaluation, Evaluation


def load_runs(evaluation: Evaluation) -> None:
    plan = evaluation.plan
    for label in plan.labels:
        checkpoint = CheckpointEvaluation(label, keep=label == plan.labels[-1])
        checkpoint.loaded = {run: load_policy(paths[label], plan.device) for run, paths in plan.runs.items()}
        checkpoint.baselines = {run: load_policy(paths[label], plan.device) for run, paths in plan.baselines.items()}
        checkpoint.policies = {  # a LeRobot policy's last checkpoint at every label (its own training length)
            run: {
                name: load_lerobot_policy(paths[run], plan.protocol.world, plan.device)
                for name, paths in plan.policies.items()
            }
            for run in plan.runs
        }
        evaluation.checkpoints[label] = checkpoint
