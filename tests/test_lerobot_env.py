"""The driving world through LeRobot's own tools: lerobot-eval, and eval during lerobot-train."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env
from lerobot.utils.import_utils import register_third_party_plugins

from tests.synthetic import pilotnet_policy

register_third_party_plugins()  # what LeRobot's commands do first: imports lerobot_policy_caril

BIN = Path(sys.executable).parent
IMAGE = "observation.images.front"


def run(command: str, *args: str) -> subprocess.CompletedProcess:
    result = subprocess.run([str(BIN / command), *args], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """An untrained 64x64 pilotnet policy saved with its processors, as lerobot-train would."""
    path = tmp_path_factory.mktemp("policy")
    for part in pilotnet_policy(IMAGE):
        part.save_pretrained(path)
    return path


def test_env_config_builds_the_driving_world_with_lerobot_features():
    config = EnvConfig.get_choice_class("caril_driving")(task="one_turn", town="town_a", image_height=48)
    assert config.features_map == {"action": "action", "pixels/front": IMAGE}
    env = make_env(config, n_envs=2)["caril_driving"][0]
    observation, _ = env.reset(seed=[0, 1])
    assert observation["pixels"]["front"].shape == (2, 48, 160, 3)
    assert env.call("_max_episode_steps")[0] == env.call("max_steps")[0]
    env.close()
    with pytest.raises(ValueError, match="unknown route"):
        EnvConfig.get_choice_class("caril_driving")(task="three_turn")


def test_lerobot_eval_drives_the_policy_and_writes_its_report(checkpoint, tmp_path):
    run(
        "lerobot-eval",
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        "--env.type=caril_driving",
        "--env.task=one_turn",
        "--env.image_height=64",
        "--env.image_width=64",
        "--eval.n_episodes=2",
        "--eval.batch_size=1",
        "--eval.use_async_envs=false",
        "--seed=3",
        f"--output_dir={tmp_path}",
    )
    info = json.loads((tmp_path / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2
    assert all(Path(p).is_file() for p in overall["video_paths"])
    metrics = info["per_task"][0]["metrics"]
    assert len(metrics["successes"]) == 2 and metrics["sum_rewards"][0] != metrics["sum_rewards"][1]


def test_lerobot_train_evaluates_in_the_driving_world(steering_dataset, tmp_path):
    run(
        "lerobot-train",
        "--dataset.repo_id=local/synthetic",
        f"--dataset.root={steering_dataset.root}",
        "--policy.type=caril",
        "--policy.backbone=pilotnet",
        "--policy.pretrained_backbone_weights=null",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--env.type=caril_driving",
        "--env.task=straight",
        "--env.image_height=64",
        "--env.image_width=64",
        "--env_eval_freq=2",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        "--eval.use_async_envs=false",
        "--steps=2",
        "--batch_size=8",
        "--num_workers=0",
        f"--output_dir={tmp_path / 'run'}",
    )
    assert list((tmp_path / "run" / "eval" / "videos_step_000002").rglob("*.mp4"))
