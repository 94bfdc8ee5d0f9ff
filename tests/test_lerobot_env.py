"""The driving world through LeRobot's own tools: lerobot-eval, and eval during lerobot-train."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env
from lerobot.utils.import_utils import register_third_party_plugins

from caril_policy.cli_support import ConfigError
from caril_policy.sim import World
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
    assert observation["pixels"]["front"].shape == (2, 48, World().image_size[1], 3)
    assert env.call("_max_episode_steps")[0] == env.call("max_steps")[0]
    env.close()
    assert config.world == World(image_size=(48, World().image_size[1]), max_steps=config.world.max_steps)


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"task": "three_turn"}, "unknown --env.task 'three_turn'; valid choices: straight, one_turn, two_turn"),
        ({"town": "town_z"}, "unknown --env.town 'town_z'; valid choices: town_a, town_b, town_c"),
        ({"camera": "rear"}, "unknown --env.camera 'rear'; valid choices: front, bev"),
        ({"image_height": 8}, "--env.image_height/--env.image_width must be (height, width), two integers from 16"),
        ({"fps": 0}, "--env.fps must be a positive integer, got 0"),
        ({"speed": 0.0}, "--env.speed must be a positive number, got 0.0"),
        ({"steering_range": 2.0}, "--env.steering_range must be at most pi/2, got 2.0"),
        ({"episode_length": -1}, "--env.episode_length must be None or a positive integer, got -1"),
    ],
)
def test_env_config_names_the_flag_of_a_bad_value(fields, message):
    with pytest.raises(ConfigError) as error:
        EnvConfig.get_choice_class("caril_driving")(**fields)
    assert str(error.value).startswith(f"--env.type=caril_driving: {message}")


def test_bad_env_and_policy_flags_reach_the_lerobot_eval_user_before_any_work(checkpoint, tmp_path):
    common = [f"--policy.path={checkpoint}", "--env.type=caril_driving", f"--output_dir={tmp_path / 'out'}"]
    for flag, message in [
        ("--env.task=three_turn", "error: --env.type=caril_driving: unknown --env.task 'three_turn'; valid choices"),
        ("--policy.correction_tau=2", "error: --policy.correction_tau must be in (0, 1], got 2"),
    ]:
        result = subprocess.run([str(BIN / "lerobot-eval"), *common, flag], capture_output=True, text=True, timeout=600)
        assert result.returncode == 1 and message in result.stderr, result.stderr[-3000:]
    assert not (tmp_path / "out").exists()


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
