"""CARIL on datasets of LeRobot's EarthRover robot's shape: two cameras, a state and a 2-D action whose
``angular_velocity`` is the steering (classified and corrected) and whose ``linear_velocity`` is regressed."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.datasets import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.utils.constants import ACTION, OBS_STATE
from safetensors.torch import load_file

from caril_policy import CarilConfig, CarilPolicy, correct_steering
from caril_policy.caril_metadata import read_caril_metadata, read_dataset_record
from caril_policy.data.lerobot_io import read_columns
from caril_policy.data.prepare import cli as prepare
from caril_policy.steering import bin_edges, choose_steering_scale, steering_scale_from_quantiles
from tests.rover_dataset import ROVER_ACTION_NAMES, write_rover_dataset
from tests.synthetic import write_steering_dataset

LEROBOT_TRAIN = str(Path(sys.executable).parent / "lerobot-train")
FRONT, REAR = "observation.images.front", "observation.images.rear"
OBSERVATION = (FRONT, REAR, OBS_STATE)
ROVER_TOWN = "drive_the_rover_along_the_road"  # caril-prepare's town of the task "drive the rover along the road"


def lerobot_train(dataset_root: Path, output: Path, *flags: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [LEROBOT_TRAIN, "--dataset.repo_id=local/rover", f"--dataset.root={dataset_root}",
         "--dataset.use_imagenet_stats=false", "--policy.type=caril", "--policy.backbone=pilotnet",
         "--policy.pretrained_backbone_weights=null", "--policy.device=cpu", "--policy.push_to_hub=false",
         "--steps=4", "--save_freq=4", "--batch_size=8", "--num_workers=0", f"--output_dir={output}", *flags],
        capture_output=True, text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip


@pytest.fixture(scope="module")
def rover(tmp_path_factory):
    return write_rover_dataset(tmp_path_factory.mktemp("rover") / "rover")


@pytest.fixture(scope="module")
def rover_run(rover, tmp_path_factory) -> Path:
    output = tmp_path_factory.mktemp("train") / "rover_run"
    result = lerobot_train(rover.root, output, "--policy.steering_action=angular_velocity", "--policy.use_state=true")
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return output / "checkpoints" / "last" / "pretrained_model"


def rover_config(**overrides) -> CarilConfig:
    kwargs = {"backbone": "pilotnet", "pretrained_backbone_weights": None, "device": "cpu", "push_to_hub": False}
    return CarilConfig(**{**kwargs, **overrides})


def batch_of(dataset, n: int = 8) -> dict:
    frames = [dataset[i] for i in range(n)]
    return {key: torch.stack([f[key] for f in frames]) for key in (*OBSERVATION, ACTION)}


def test_lerobot_train_trains_on_two_cameras_a_state_and_a_2d_action(rover_run, rover):
    config = json.loads((rover_run / "config.json").read_text())
    assert config["steering_action"] == "angular_velocity" and config["use_state"] is True
    assert config["action_feature_names"] == ROVER_ACTION_NAMES  # lerobot-rollout orders the robot's action by it
    assert config["output_features"][ACTION]["shape"] == [2]
    # No CARIL record: the scale comes from the steering's quantiles, not the linear velocity's.
    q01, q99 = (rover.meta.stats[ACTION][q] for q in ("q01", "q99"))
    assert config["steering_scale"] == steering_scale_from_quantiles(float(q01[1]), float(q99[1]))
    assert steering_scale_from_quantiles(float(q01[1]), float(q99[1])) != steering_scale_from_quantiles(
        float(q01[0]), float(q99[0])
    )
    weights = load_file(rover_run / "model.safetensors")
    assert weights["model.action_head.1.weight"].shape == (1, 64)  # linear velocity, regressed plainly
    assert weights["model.regression_head.0.0.weight"].shape[1] == 128 + 22  # trunk features + the state


def test_select_action_returns_both_values_with_the_correction_on_the_steering_only(rover_run, rover):
    policy = CarilPolicy.from_pretrained(rover_run)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(rover_run))
    with torch.no_grad():
        policy.model.classification_head[-1].bias[10] = 30.0  # sure of the rightmost bin: case 2 corrects
    observation = preprocessor({key: batch_of(rover)[key] for key in OBSERVATION})
    action = postprocessor(policy.select_action(observation))
    assert action.shape == (8, 2)

    config = policy.config
    regression, logits, others = policy.model.forward_all(observation[FRONT], observation[OBS_STATE])
    expected = correct_steering(
        regression,
        logits.softmax(dim=1),
        bin_edges(config.num_bins),
        tau=config.correction_tau,
        low_confidence=config.correction_low_confidence,
        entropy_threshold=config.correction_entropy_threshold,
        n_samples=config.correction_samples,
        mode=config.correction_mode,
        generator=torch.Generator().manual_seed(config.correction_seed),
    )
    assert (expected.case == 2).all()
    assert torch.equal(action[:, 1], expected.steering / config.steering_scale)  # angular velocity, corrected
    assert not torch.allclose(action[:, 1], regression / config.steering_scale)
    assert torch.equal(action[:, 0], others[:, 0])  # linear velocity, as its head regresses it
    assert torch.equal(policy.last_step.action, action)
    uncorrected = policy.select_action(observation, correction=False)
    assert torch.equal(uncorrected[:, 1], regression / config.steering_scale)
    assert torch.equal(uncorrected[:, 0], action[:, 0])


def test_the_state_is_ignored_unless_use_state(rover):
    torch.manual_seed(0)
    policy = make_policy(rover_config(steering_action="angular_velocity"), ds_meta=rover.meta)
    batch = batch_of(rover)
    shifted = {**batch, OBS_STATE: batch[OBS_STATE] + 5.0}
    assert torch.equal(policy.select_action(batch), policy.select_action(shifted))
    assert policy.model.regression_head[0][0].in_features == 128
    fed = make_policy(rover_config(steering_action="angular_velocity", use_state=True), ds_meta=rover.meta)
    fed.reset()
    first = fed.select_action(batch)
    fed.reset()
    assert not torch.equal(first, fed.select_action(shifted))


def test_training_loss_adds_the_other_dimensions_mse(rover):
    torch.manual_seed(0)
    policy = make_policy(rover_config(steering_action="angular_velocity"), ds_meta=rover.meta)
    policy.eval()  # no dropout: the loss is a function of the batch
    batch = batch_of(rover)
    loss, info = policy.forward(batch)
    others = policy.model.forward_all(batch[FRONT])[2]
    other_mse = ((others[:, 0] - batch[ACTION][:, 0]) ** 2).mean()
    assert info["mse_other_actions"] == pytest.approx(other_mse.item(), rel=1e-6)
    expected = 0.5 * info["mse"] + 0.5 * info["cross_entropy"] + 0.5 * info["mse_other_actions"]
    assert loss.item() == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            {},
            r"the action must be 1-dimensional steering, got shape \(2,\) \(names \['linear_velocity', "
            r"'angular_velocity'\]\); or name its steering dimension with --policy.steering_action=<name>",
        ),
        (
            {"steering_action": "yaw"},
            "--policy.steering_action=yaw is not a dimension of the action; its dimensions: linear_velocity, "
            "angular_velocity",
        ),
    ],
)
def test_a_multi_dimensional_action_needs_its_steering_named(rover, overrides, message):
    config = rover_config(**overrides)
    with pytest.raises(ValueError, match=message):
        config.check_dataset(rover.meta.features)  # the dataset check, before any policy is built
    with pytest.raises(ValueError, match=message):
        make_policy(rover_config(**overrides), ds_meta=rover.meta)
    assert config.output_features == {}  # the check leaves the config as it was


def test_use_state_without_a_state_is_refused(steering_dataset):
    with pytest.raises(ValueError, match=r"--policy.use_state=true but the dataset has no observation\.state"):
        rover_config(use_state=True).check_dataset(steering_dataset.meta.features)


def test_several_cameras_without_a_front_one_are_refused_by_lerobot_train_naming_them(tmp_path):
    left_right = write_rover_dataset(tmp_path / "lr", episodes=1, frames=4, cameras=("left", "right"))
    result = lerobot_train(left_right.root, tmp_path / "out", "--policy.steering_action=angular_velocity")
    assert result.returncode != 0
    expected = (
        "several image features ['observation.images.left', 'observation.images.right'] and none is "
        "observation.images.front: choose the camera to drive from with --policy.image_key=<one of them>"
    )
    assert any(line.endswith(expected) for line in (result.stdout + result.stderr).splitlines())
    chosen = make_policy(
        rover_config(steering_action="angular_velocity", image_key="observation.images.right"),
        ds_meta=left_right.meta,
    )
    assert chosen.image_key == "observation.images.right"


def test_the_policy_reads_the_steering_scale_from_dataset_stats_like_make_policy_passes_it(rover, tmp_path):
    """``CarilPolicy(config, dataset_stats=...)``: the keyword LeRobot's make_policy passes to every policy."""
    features = {
        FRONT: PolicyFeature(FeatureType.VISUAL, (3, 64, 80)),
        OBS_STATE: PolicyFeature(FeatureType.STATE, (22,)),
    }
    config = rover_config(
        steering_action="angular_velocity",
        action_feature_names=ROVER_ACTION_NAMES,
        input_features=features,
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (2,))},
    )
    stats = rover.meta.stats
    policy = CarilPolicy(config, dataset_stats=stats)
    low, high = float(stats[ACTION]["q01"][1]), float(stats[ACTION]["q99"][1])
    assert policy.config.steering_scale == steering_scale_from_quantiles(low, high)
    assert make_policy(rover_config(steering_action="angular_velocity"), ds_meta=rover.meta).config.steering_scale == (
        policy.config.steering_scale
    )
    one_d = write_steering_dataset(tmp_path / "one_d", episodes=2, frames=8, caril_metadata=False)

    def plain():
        return rover_config(
            input_features={FRONT: PolicyFeature(FeatureType.VISUAL, (3, 64, 64))},
            output_features={ACTION: PolicyFeature(FeatureType.ACTION, (1,))},
        )

    low, high = (float(one_d.meta.stats[ACTION][q][0]) for q in ("q01", "q99"))
    assert CarilPolicy(plain(), dataset_stats=one_d.meta.stats).config.steering_scale == (
        steering_scale_from_quantiles(low, high)
    )
    with pytest.raises(ValueError, match="the dataset_stats given record no action quantiles"):
        CarilPolicy(plain(), dataset_stats={ACTION: {"mean": torch.zeros(1)}})


def test_caril_prepare_balances_on_the_steering_and_mirrors_only_it(rover, tmp_path, capsys):
    """A lerobot-record dataset (no CARIL record, its own task string): the task is the town, the scale is
    chosen from the steering labels, and a mirrored copy negates the angular velocity only."""
    args = ["--steering-action", "angular_velocity", "--train-towns", "", "--split-towns", ROVER_TOWN]
    with pytest.raises(SystemExit):
        prepare.main(["--input", str(rover.root), "--output", str(tmp_path / "refused"), *args])
    assert "--flip train: --input" in capsys.readouterr().err and not (tmp_path / "refused").exists()
    with pytest.raises(SystemExit):
        prepare.main(["--input", str(rover.root), "--output", str(tmp_path / "x"), "--flip", "none"])
    assert "2-dimensional action (linear_velocity, angular_velocity); name its steering with --steering-action" in (
        capsys.readouterr().err
    )

    stateless = write_rover_dataset(tmp_path / "stateless", state=False)
    out = tmp_path / "prepared"
    assert prepare.main(["--input", str(stateless.root), "--output", str(out), "--seed", "1", *args]) == 0
    angular = torch.tensor(read_columns(stateless.root, [ACTION])[ACTION].tolist())[:, 1]
    train = LeRobotDataset("local/train", root=out / "train")
    caril = read_caril_metadata(out / "train")
    assert caril["steering_scale"] == choose_steering_scale(angular) and caril["steering_range_rad"] is None
    assert caril["steering_action"] == "angular_velocity"
    assert read_dataset_record(out / "train")["steering_action"] == "angular_velocity"  # travels in info.json too
    assert train.meta.features[ACTION]["names"] == ROVER_ACTION_NAMES and REAR in train.meta.features
    columns = read_columns(out / "train", [ACTION, "source.flipped", "source.episode_index", "source.frame_index"])
    source_actions = read_columns(stateless.root, [ACTION, "episode_index", "frame_index"])
    keys = zip(source_actions["episode_index"], source_actions["frame_index"], strict=True)
    row_of = {(int(e), int(f)): row for row, (e, f) in enumerate(keys)}
    by_frame = {key: source_actions[ACTION][row] for key, row in row_of.items()}
    flipped = columns["source.flipped"].reshape(-1)
    assert flipped.any() and (~flipped).any()
    for action, mirrored, episode, frame in zip(
        columns[ACTION], flipped, columns["source.episode_index"], columns["source.frame_index"], strict=True
    ):
        original = by_frame[(int(episode), int(frame))]
        assert action[0] == original[0]  # linear velocity kept
        assert action[1] == (-original[1] if mirrored else original[1])  # angular velocity negated when mirrored
    mirrored_row = int(np.flatnonzero(flipped)[0])
    source_row = row_of[
        (int(columns["source.episode_index"][mirrored_row]), int(columns["source.frame_index"][mirrored_row]))
    ]
    for camera in (FRONT, REAR):
        assert torch.equal(train[mirrored_row][camera], stateless[source_row][camera].flip(-1))  # reversed left-right
    policy = make_policy(rover_config(steering_action="angular_velocity"), ds_meta=train.meta)
    assert policy.config.steering_scale == caril["steering_scale"]
