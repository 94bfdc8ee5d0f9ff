"""Stage 2 of caril-eval, offline predictions and quality: each checkpoint on the test split, the shifted
sets and the validation set, frame by frame; its classification report, calibration (with the fitted
temperature) and uncertainty quality."""

from pathlib import Path

from lerobot.datasets import LeRobotDataset

from caril_policy.evaluation.offline.offline_metrics import offline_metrics
from caril_policy.evaluation.offline.uncertainty_quality import offline_quality, predict_frames
from caril_policy.evaluation.state import Evaluation


def _dataset(root: Path) -> LeRobotDataset:
    return LeRobotDataset(repo_id=f"local/{root.name}", root=root)


def predict_offline(evaluation: Evaluation) -> None:
    plan = evaluation.plan
    for checkpoint in evaluation.checkpoints.values():
        loaded = checkpoint.loaded
        sets = {"test": _dataset(plan.test_root)} | {name: _dataset(root) for name, root in plan.offline_sets.items()}
        checkpoint.frames = {
            run: {name: predict_frames(policy, data, plan.mc_passes) for name, data in sets.items()}
            for run, policy in loaded.items()
        }
        checkpoint.validation = (
            {run: predict_frames(policy, _dataset(plan.val_root), plan.mc_passes) for run, policy in loaded.items()}
            if plan.val_root is not None
            else None
        )
        config = next(iter(loaded.values())).policy.config
        checkpoint.quality = offline_quality(checkpoint.frames, checkpoint.validation, bin_width=2.0 / config.num_bins)
        checkpoint.classification = {
            run: offline_metrics(f["test"], policy.policy.config.num_bins, policy.policy.config.steering_scale)
            for (run, f), policy in zip(checkpoint.frames.items(), loaded.values(), strict=True)
        }
