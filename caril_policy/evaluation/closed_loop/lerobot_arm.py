"""Any LeRobot policy checkpoint as a caril-eval arm: ``caril-eval --policy act=TRAIN_DIR`` (one per training run).

The checkpoint (the last of the lerobot-train output_dir) is loaded as ``lerobot-eval`` loads one: its config with
``PreTrainedConfig.from_pretrained``, the policy with LeRobot's ``make_policy`` (features from the driving env's
config) and its processors with ``make_pre_post_processors``. It drives the same scenarios as the CARIL arms,
from the same ``observation.images.<camera>``; CARIL's diagnostics (confidence, entropy, case, ...) are NaN.

Action chunks: a policy that predicts ``n_action_steps`` actions per call (ACT) keeps them in a queue, as its own
``select_action`` does, but one queue per trial: ``select_action`` holds one queue for its whole batch, and a
batch of caril-eval's trials changes rows as trials end (and comes in chunks of the rollout's fixed size), so a
shared queue would hand one trial's actions to another. A trial whose queue is empty gets the first
``n_action_steps`` actions of ``predict_action_chunk`` (what ``select_action`` calls), one batched call for all
the trials of a chunk (they step together, so they refill together).
"""

from __future__ import annotations

import re
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.utils.constants import ACTION

from caril_policy.cli_support import UsageError
from caril_policy.evaluation.checkpoints import IMAGE_PREFIX, train_dir_checkpoints
from caril_policy.lerobot_patches import install_act_for_driving_datasets
from caril_policy.sim.lerobot_env import CarilDrivingEnvConfig
from caril_policy.sim.world import World

FLAG = "--policy"
NAME = re.compile(r"[a-z][a-z0-9_]*")


def parse_policy_flags(items: list[str], reserved) -> dict[str, list[Path]]:
    """``NAME=TRAIN_DIR`` of each ``--policy`` (in order): a new lower-case name that no other arm has."""
    policies: dict[str, list[Path]] = {}
    for item in items:
        name, _, directory = item.partition("=")
        if not NAME.fullmatch(name) or not directory:
            raise UsageError(f"{FLAG} wants NAME=TRAIN_DIR with a lower-case name (letters, digits, _), got {item!r}")
        if name in reserved:
            raise UsageError(f"{FLAG} {item!r}: {name!r} is already an arm of caril-eval; name the policy otherwise")
        policies.setdefault(name, [])
        policies[name].append(Path(directory))
    return policies


def policy_runs(policies: dict[str, list[Path]], runs: list[str]) -> dict[str, dict[str, str]]:
    """NAME -> CARIL run -> the last ``pretrained_model`` of the policy's training run given for it (the
    ``--policy NAME=...`` flags of one name, in the order of the runs); each checkpoint's config is checked."""
    checkpoints: dict[str, dict[str, str]] = {}
    for name, directories in policies.items():
        if len(directories) != len(runs):
            raise UsageError(
                f"give one {FLAG} {name}=TRAIN_DIR per training run ({len(runs)}, in the order of --train-dir), "
                f"got {len(directories)}"
            )
        checkpoints[name] = {}
        for run, directory in zip(runs, directories, strict=True):
            try:
                (path,) = train_dir_checkpoints(directory, "last").values()
            except UsageError as error:
                raise UsageError(f"{FLAG} {name}={directory}: {error}") from None
            try:
                PreTrainedConfig.from_pretrained(path)
            except Exception as error:  # LeRobot's config loader raises many kinds, some over several lines
                last = (str(error).strip().splitlines() or [type(error).__name__])[-1]
                raise UsageError(f"{FLAG} {name}={directory}: not a LeRobot policy checkpoint ({last})") from None
            checkpoints[name][run] = path
    return checkpoints


def check_drivable(name: str, path: str, world: World) -> None:
    """Refuse, in one line naming the flag, a policy the driving world cannot drive: inputs other than its
    camera, another image size, an action other than the steering, or inference that needs history."""
    config = PreTrainedConfig.from_pretrained(path)
    camera = f"{IMAGE_PREFIX}{world.camera}"
    where = f"{FLAG} {name}={path}"
    for key, feature in (config.input_features or {}).items():
        if key != camera or feature.type is not FeatureType.VISUAL:
            raise UsageError(f"{where}: the policy reads {key!r}; the driving world gives only {camera!r}")
        if tuple(feature.shape[1:]) != tuple(world.image_size):
            raise UsageError(
                f"{where}: the policy sees {tuple(feature.shape[1:])} images, the runs' world {tuple(world.image_size)}"
            )
    action = (config.output_features or {}).get(ACTION)
    if action is None or tuple(action.shape) != (1,):
        raise UsageError(f"{where}: the policy's action must be the steering, shape (1,), got {action}")
    if getattr(config, "n_obs_steps", 1) != 1 or getattr(config, "temporal_ensemble_coeff", None) is not None:
        raise UsageError(
            f"{where}: caril-eval drives policies that act on the current frame alone (n_obs_steps 1, no temporal "
            "ensembling); retrain with those, or drive it with lerobot-eval --env.type=caril_driving"
        )


@dataclass(frozen=True)
class LoadedLerobotPolicy:
    """A LeRobot policy checkpoint with its LeRobot processors."""

    path: str
    policy: Any  # a PreTrainedPolicy
    preprocessor: Any
    postprocessor: Any


def load_lerobot_policy(path: str, world: World, device: str = "cpu") -> LoadedLerobotPolicy:
    """The checkpoint at ``path`` with its processors, loaded as lerobot-eval loads one."""
    install_act_for_driving_datasets()  # as LeRobot's commands have it (lerobot_policy_caril)
    config = PreTrainedConfig.from_pretrained(path)
    config.pretrained_path, config.device = Path(path), device
    env = CarilDrivingEnvConfig(
        image_height=world.image_size[0],
        image_width=world.image_size[1],
        camera=world.camera,
        steering_range=world.steering_range,
    )
    policy = make_policy(config, env_cfg=env)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        config, pretrained_path=str(path), preprocessor_overrides={"device_processor": {"device": device}}
    )
    return LoadedLerobotPolicy(str(path), policy, preprocessor, postprocessor)


class LerobotArm:
    """Steers with a LeRobot policy's actions, one action queue per trial (see the module docs); every
    diagnostic in ``diagnostics`` but ``policy_action`` and ``expert_driving`` is NaN."""

    def __init__(self, loaded: LoadedLerobotPolicy, diagnostics: tuple[str, ...]):
        install_act_for_driving_datasets()  # also in a spawned evaluation worker, which unpickled the policy
        self.loaded, self.diagnostics = loaded, diagnostics
        self.action_steps = getattr(loaded.policy.config, "n_action_steps", 1)
        self.queues: list[deque] = []

    def begin(self, stream_seeds: list[int]) -> None:
        self.loaded.policy.reset()
        self.queues = [deque() for _ in stream_seeds]

    @torch.no_grad()
    def act(self, observation: dict, rows: list[int], expert: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        batch = self.loaded.preprocessor(observation)
        size = len(expert)
        if any(not self.queues[row] for row in rows):
            chunk = self.loaded.policy.predict_action_chunk(batch)[:, : self.action_steps]
            for position, row in enumerate(rows):
                if not self.queues[row]:
                    self.queues[row].extend(chunk[position])
        steps = [self.queues[row].popleft() for row in rows]
        raw = torch.stack(steps + [steps[0]] * (size - len(rows)))  # padding rows: discarded by the rollout
        action = self.loaded.postprocessor(raw).cpu().numpy()
        diagnostics = {key: np.full(size, np.nan) for key in self.diagnostics}
        return action, diagnostics | {"expert_driving": np.zeros(size), "policy_action": action[:, 0]}
