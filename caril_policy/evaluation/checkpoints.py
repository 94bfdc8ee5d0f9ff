"""Where a training run's checkpoints are, and what a checkpoint was trained on (its world, its dataset):
read by caril-eval's plan and by caril-dagger. Light to import (no torch)."""

from __future__ import annotations

import json
from pathlib import Path

from caril_policy.cli_support import UsageError
from caril_policy.sim.world import World

IMAGE_PREFIX = "observation.images."


def train_dir_checkpoints(train_dir: Path, which: str) -> dict[str, str]:
    """Checkpoint label (``step_<n>``) -> ``pretrained_model`` path of a lerobot-train output_dir: its last
    checkpoint (``which="last"``) or its first and last (``"first,last"``)."""
    steps = sorted(
        (p for p in (train_dir / "checkpoints").glob("[0-9]*") if (p / "pretrained_model").is_dir()),
        key=lambda p: int(p.name),
    )
    if not steps:
        raise UsageError(f"no checkpoints under {train_dir / 'checkpoints'} (is it a lerobot-train output_dir?)")
    chosen = [steps[-1]] if which == "last" else list(dict.fromkeys([steps[0], steps[-1]]))
    return {f"step_{int(step.name)}": str(step / "pretrained_model") for step in chosen}


def trained_world(config) -> World:
    """The world a checkpoint's training data were recorded in (carried in its config), with the
    policy's camera, image size and steering range, and no step limit but the route's own."""
    key = config.image_feature_key
    if not key.startswith(IMAGE_PREFIX):
        raise UsageError(f"the policy drives from {key!r}; the driving world provides {IMAGE_PREFIX}<camera>")
    if config.steering_range_rad is None:
        raise UsageError("the checkpoint records no steering_range_rad; it was not trained on a caril-collect dataset")
    return config.trained_world(fallback=World())


def training_dataset_root(checkpoint: str) -> Path | None:
    """The local root of the dataset a checkpoint was trained on, from its train_config.json."""
    config = Path(checkpoint) / "train_config.json"
    if not config.is_file():
        return None
    root = json.loads(config.read_text()).get("dataset", {}).get("root")
    return Path(root) if root else None
