"""The driving world through LeRobot's own tools: lerobot-eval, and eval during lerobot-train."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env
from lerobot.utils.import_utils import register_third_party_plugins

from caril_policy.cli_support import ConfigError
from caril_policy.configuration_caril import CarilConfig
from caril_policy.evaluation.checkpoints import trained_world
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


@pytest.fixture(scope="module")
def world_checkpoint(tmp_path_factory) -> Path:
    """The same policy as ``checkpoint``, trained (as a caril-collect dataset records it) in the default world."""
    path = tmp_path_factory.mktemp("world_policy")
    policy, *processors = pilotnet_policy(IMAGE)
    policy.config.world = World().to_dict()
    policy.config.steering_range_rad = World().steering_range
    for part in (policy, *processors):
        part.save_pretrained(path)
    return path


def caril_config(world: World | None, image_key: str = IMAGE, size: int = 64) -> CarilConfig:
    return CarilConfig(
        backbone="pilotnet",
        pretrained_backbone_weights=None,
        steering_scale=1.0,
        steering_range_rad=None if world is None else world.steering_range,
        world=None if world is None else world.to_dict(),
        input_features={image_key: PolicyFeature(FeatureType.VISUAL, (3, size, size))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (1,))},
    )


def test_the_trained_world_is_the_recorded_one_with_the_policys_own_inputs():
    recorded = World(speed=12.0, max_steps=50)
    config = caril_config(recorded, image_key="observation.images.bev", size=32)
    config.steering_range_rad = 0.3
    expected = recorded.replace(camera="bev", image_size=(32, 32), steering_range=0.3, max_steps=None)
    assert config.trained_world() == expected == trained_world(config)
    assert caril_config(None).trained_world() is None
    assert caril_config(None).trained_world(fallback=World()) == World()


def test_world_differences_name_the_policys_settings_only():
    world = World()
    assert world.differences(world.replace(steering_range=world.steering_range * (1 + 1e-12), speed=20.0)) == {}
    assert world.differences(world.replace(camera="bev", image_size=(48, 64), steering_range=0.1)) == {
        "steering_range": (world.steering_range, 0.1),
        "image_size": ((64, 64), (48, 64)),
        "camera": ("front", "bev"),
    }


def test_the_env_config_checks_a_caril_policy_against_its_world(caplog):
    make = EnvConfig.get_choice_class("caril_driving")
    trained, unrecorded = caril_config(World()), caril_config(None)
    with pytest.raises(ConfigError, match=r": --env\.camera=bev \(the policy's: front\)\. Set these"):
        make(camera="bev").check_policy(trained)
    make(speed=12.0).check_policy(trained)  # not a setting the policy learnt
    make(camera="bev").check_policy(None)  # lerobot-eval without --policy.path: a policy from scratch
    broken = caril_config(World())
    broken.world["camera"] = "rear"
    with pytest.raises(ConfigError, match=r"^--policy\.path: the checkpoint's training world .* unknown camera 'rear'"):
        make().check_policy(broken)
    with caplog.at_level("INFO", logger="root"):
        make(camera="bev").check_policy(unrecorded)
        make(camera="bev", allow_world_mismatch=True).check_policy(trained)
    logged = [(r.levelname, r.message) for r in caplog.records if "--env." in r.message]
    assert [level for level, _ in logged] == ["INFO", "WARNING"], logged
    assert "records no training world" in logged[0][1] and "--env.camera=bev (the policy's: front)" in logged[1][1]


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


@pytest.mark.parametrize(
    ("flag", "mismatch"),
    [
        ("--env.steering_range=0.1", f"--env.steering_range=0.1 (the policy's: {World().steering_range})"),
        ("--env.image_height=48", "--env.image_height=48 (the policy's: 64)"),
    ],
)
def test_lerobot_eval_refuses_a_world_the_policy_was_not_trained_in_before_any_work(
    world_checkpoint, tmp_path, flag, mismatch
):
    out = tmp_path / "out"
    result = subprocess.run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={world_checkpoint}",
            "--env.type=caril_driving",
            flag,
            f"--output_dir={out}",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    message = (
        "error: --env.type=caril_driving: the env differs from the world the policy was trained in: "
        f"{mismatch}. Set these to the policy's values, or pass --env.allow_world_mismatch=true to drive the "
        "policy in this world anyway"
    )
    assert result.returncode == 1 and message in result.stderr, result.stderr[-3000:]
    assert "Making environment" not in result.stderr + result.stdout and not out.exists()


def test_lerobot_eval_drives_in_another_world_when_told_to_and_warns(world_checkpoint, tmp_path):
    result = run(
        "lerobot-eval",
        f"--policy.path={world_checkpoint}",
        "--policy.device=cpu",
        "--env.type=caril_driving",
        "--env.steering_range=0.1",
        "--env.allow_world_mismatch=true",
        "--env.episode_length=3",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        "--eval.use_async_envs=false",
        f"--output_dir={tmp_path}",
    )
    assert (
        "WARNING" in result.stderr
        and "--env.allow_world_mismatch=true: driving the policy in a world it was not trained in: "
        f"--env.steering_range=0.1 (the policy's: {World().steering_range})"
        in result.stderr
    ), result.stderr[-3000:]
    assert json.loads((tmp_path / "eval_info.json").read_text())["overall"]["n_episodes"] == 1


def test_lerobot_eval_drives_the_policy_and_writes_its_report(checkpoint, tmp_path):
    result = run(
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
    assert "the policy's checkpoint records no training world" in result.stderr  # an untrained policy has none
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
