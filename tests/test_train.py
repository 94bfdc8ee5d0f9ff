"""The real `lerobot-train` entry point trains, checkpoints, reloads and resumes the CARIL policy."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import draccus
import pytest
import torch
from draccus.utils import DecodingError
from lerobot.configs import PreTrainedConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.utils.constants import ACTION
from safetensors.torch import load_file

from caril_policy import CarilPolicy
from caril_policy.frame_cache import BUDGET_ENV
from caril_policy.steering import steering_scale_from_quantiles
from tests.synthetic import STEERING_SCALE, write_steering_dataset

LEROBOT_TRAIN = str(Path(sys.executable).parent / "lerobot-train")
CONFIGS = Path(__file__).parents[1] / "configs"
IMAGE = "observation.images.front"


def lerobot_train(*args: str, env: dict[str, str] | None = None) -> str:
    """Run the real lerobot-train; returns its log (stdout and stderr)."""
    result = subprocess.run(
        [LEROBOT_TRAIN, *args], capture_output=True, text=True, timeout=600, env={**os.environ, **(env or {})}
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result.stdout + result.stderr


def train_run(dataset_root: Path, output: Path, steps: int) -> Path:
    """A pilotnet run on the synthetic dataset (4 batches of 16 per epoch), a checkpoint every 3 steps."""
    train_synthetic(dataset_root, output, steps)
    return output


def train_synthetic(dataset_root: Path, output: Path, steps: int = 6, env: dict[str, str] | None = None) -> str:
    """:func:`train_run`, returning lerobot-train's log."""
    return lerobot_train(
        "--dataset.repo_id=local/synthetic",
        f"--dataset.root={dataset_root}",
        "--dataset.use_imagenet_stats=false",
        "--policy.type=caril",
        "--policy.backbone=pilotnet",
        "--policy.pretrained_backbone_weights=null",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--policy.optimizer_lr=1e-3",
        "--policy.optimizer_lr_decay_steps=10",
        f"--steps={steps}",
        "--save_freq=3",
        "--batch_size=16",
        "--num_workers=0",
        f"--output_dir={output}",
        env=env,
    )


@pytest.fixture(scope="module")
def trained_with_log(steering_dataset, tmp_path_factory) -> tuple[Path, str]:
    output = tmp_path_factory.mktemp("train") / "run"
    return output, train_synthetic(steering_dataset.root, output)


@pytest.fixture(scope="module")
def trained(trained_with_log) -> Path:
    return trained_with_log[0]


def weights(run: Path, step: int) -> dict[str, torch.Tensor]:
    return load_file(run / "checkpoints" / f"{step:06d}" / "pretrained_model" / "model.safetensors")


@pytest.fixture(scope="module")
def resumed(trained) -> Path:
    """``trained`` resumed from its step-6 checkpoint (mid-epoch) to step 9."""
    config_path = trained / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    lerobot_train(f"--config_path={config_path}", "--resume=true", "--steps=9")
    return trained


@pytest.fixture(scope="module")
def uninterrupted(steering_dataset, tmp_path_factory) -> Path:
    return train_run(steering_dataset.root, tmp_path_factory.mktemp("train") / "uninterrupted", steps=9)


def test_bad_policy_flags_reach_the_lerobot_train_user_before_any_work(tmp_path):
    started = time.perf_counter()
    result = subprocess.run(
        [LEROBOT_TRAIN, "--policy.type=caril", "--policy.backbone=resnet9000", "--policy.push_to_hub=false",
         "--dataset.repo_id=local/none", f"--dataset.root={tmp_path / 'none'}", f"--output_dir={tmp_path / 'out'}"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode == 1
    assert "--policy.backbone is 'resnet9000'; choose one of resnet50, resnet18, pilotnet" in result.stderr
    assert "Couldn't instantiate" not in result.stderr
    assert not (tmp_path / "none").exists() and not (tmp_path / "out").exists()  # no dataset loaded, nothing written
    assert time.perf_counter() - started < 60


@pytest.mark.parametrize(
    ("flag", "message"),
    [
        ("--policy.correction_tau=1.5", r"--policy.correction_tau must be in (0, 1], got 1.5"),
        ("--policy.num_bins=1", "--policy.num_bins must be at least 2, got 1"),
        ("--policy.dropout=1.5", "--policy.dropout must be in [0, 1), got 1.5"),
    ],
)
def test_lerobot_train_parses_our_config_errors_through_draccus(flag, message):
    """The parse lerobot-train runs first (its failures print as "error: <message>")."""
    with pytest.raises(DecodingError) as error:
        draccus.parse(TrainPipelineConfig, args=["--policy.type=caril", flag, "--dataset.repo_id=local/x"])
    assert message in str(error.value)


def test_checkpoint_records_the_policy_the_scheduler_and_the_datasets_steering_units(trained):
    checkpoint = trained / "checkpoints" / "000006"
    config = json.loads((checkpoint / "pretrained_model" / "config.json").read_text())
    assert config["type"] == "caril"
    assert config["steering_scale"] == STEERING_SCALE and config["steering_range_rad"] == 0.6
    train_config = json.loads((checkpoint / "pretrained_model" / "train_config.json").read_text())
    assert train_config["scheduler"]["type"] == "exponential_decay"
    assert train_config["optimizer"]["type"] == "adam"
    scheduler = json.loads((checkpoint / "training_state" / "scheduler_state.json").read_text())
    assert scheduler["last_epoch"] == 6
    assert scheduler["_last_lr"][0] == pytest.approx(1e-3 * 0.96 ** (6 / 10))


def test_checkpoint_reloads_identically_with_from_pretrained_and_make_policy(trained, steering_dataset):
    path = trained / "checkpoints" / "last" / "pretrained_model"
    direct = CarilPolicy.from_pretrained(path)
    config = PreTrainedConfig.from_pretrained(path)
    config.pretrained_path = path
    factory = make_policy(config, ds_meta=steering_dataset.meta)
    assert isinstance(factory, CarilPolicy)
    preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path=str(path))
    frames = [steering_dataset[i] for i in range(8)]
    batch = preprocessor({key: torch.stack([f[key] for f in frames]) for key in direct.config.input_features})
    actions = [postprocessor(policy.select_action(batch)) for policy in (direct, factory)]
    assert actions[0].shape == (8, 1)
    assert torch.equal(actions[0], actions[1])
    assert torch.equal(direct.last_step.probs, factory.last_step.probs)
    loss, _ = factory.forward({**batch, ACTION: torch.stack([f[ACTION] for f in frames])})
    assert torch.isfinite(loss)
    one_channel = {IMAGE: torch.stack([f[IMAGE] for f in frames])[:, :1]}
    with pytest.raises(ValueError, match=r"shape \(B, 3, 64, 64\), got \(8, 1, 64, 64\)"):
        preprocessor(one_channel)  # the saved pipeline checks the image before normalising it


def test_resume_continues_the_schedule(resumed):
    scheduler = json.loads((resumed / "checkpoints" / "000009" / "training_state" / "scheduler_state.json").read_text())
    assert scheduler["last_epoch"] == 9
    assert scheduler["_last_lr"][0] == pytest.approx(1e-3 * 0.96 ** (9 / 10))


def test_training_on_the_cpu_is_deterministic(trained, uninterrupted):
    """Two runs from the same seed agree bit for bit, so a resumed run that differs has lost state."""
    for step in (3, 6):
        first, second = weights(trained, step), weights(uninterrupted, step)
        assert all(torch.equal(first[key], second[key]) for key in first)


@pytest.mark.xfail(
    strict=True,
    reason="LeRobot 0.6.1: accelerate's DataLoaderShard.set_epoch(0) rewinds the resumed EpisodeAwareSampler to "
    "epoch 0, and the new DataLoader iterator draws its base seed from the just-restored torch RNG (README: Resume)",
)
def test_a_resumed_run_matches_an_uninterrupted_one(resumed, uninterrupted):
    first, second = weights(resumed, 9), weights(uninterrupted, 9)
    assert all(torch.equal(first[key], second[key]) for key in first)


@pytest.mark.parametrize("name", ["train_quickstart.json", "train_paper.json"])
def test_shipped_training_configs_parse(name):
    config = TrainPipelineConfig.from_pretrained(str(CONFIGS / name))
    assert config.policy.type == "caril"


def test_the_frame_cache_trains_exactly_like_lerobots_reader(trained_with_log, steering_dataset, tmp_path):
    output, log = trained_with_log
    assert f"decoded {len(steering_dataset)} frames" in log
    log_uncached = train_synthetic(steering_dataset.root, tmp_path / "uncached", env={BUDGET_ENV: "0"})
    assert "frame cache off" in log_uncached
    weights = "checkpoints/000006/pretrained_model/model.safetensors"
    assert (output / weights).read_bytes() == (tmp_path / "uncached" / weights).read_bytes()


def test_any_lerobot_dataset_trains_with_a_steering_scale_from_its_action_stats(tmp_path):
    dataset = write_steering_dataset(tmp_path / "plain", image_key="observation.image", caril_metadata=False)
    assert not (dataset.root / "meta" / "caril.json").exists()
    log = lerobot_train(
        "--policy.type=caril",
        "--dataset.repo_id=local/plain",
        f"--dataset.root={dataset.root}",
        "--policy.pretrained_backbone_weights=null",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        "--steps=2",
        "--batch_size=8",
        f"--output_dir={tmp_path / 'run'}",
    )
    stats = json.loads((dataset.root / "meta" / "stats.json").read_text())["action"]
    expected = steering_scale_from_quantiles(stats["q01"][0], stats["q99"][0])
    assert expected == 2.0  # labels in +-0.5: the largest candidate scale that keeps q01 and q99 inside +-1
    assert "steering_scale=2 from the action statistics" in log
    config = json.loads((tmp_path / "run" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert config["steering_scale"] == expected and config["steering_range_rad"] is None
    assert config["backbone"] == "resnet50" and config["image_key"] is None


def test_two_cpu_processes_train_one_policy_with_torchrun(steering_dataset, tmp_path):
    """torchrun starts two ranks; LeRobot's trainer (accelerate) runs them as one data-parallel job."""
    output = tmp_path / "ddp"
    command = [
        str(Path(sys.executable).parent / "torchrun"), "--standalone", "--nproc_per_node=2", LEROBOT_TRAIN,
        "--dataset.repo_id=local/synthetic", f"--dataset.root={steering_dataset.root}",
        "--dataset.use_imagenet_stats=false", "--policy.type=caril", "--policy.backbone=pilotnet",
        "--policy.pretrained_backbone_weights=null", "--policy.device=cpu", "--policy.push_to_hub=false",
        "--steps=4", "--save_freq=4", "--log_freq=4", "--batch_size=8", "--num_workers=0", f"--output_dir={output}",
    ]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=600)
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-4000:]
    assert "Effective batch size: 8 x 2 = 16" in log
    assert "step:4 smpl:64 " in log  # 4 steps x 8 frames x 2 ranks
    assert "CARIL frame cache for local/synthetic: decoded" in log  # (only the main rank logs at INFO)
    assert sorted(p.name for p in (output / "checkpoints").iterdir()) == ["000004", "last"]
    checkpoint = output / "checkpoints" / "000004"
    state = json.loads((checkpoint / "training_state" / "training_step.json").read_text())
    assert state["step"] == 4 and state.get("num_processes") == 2
    policy = CarilPolicy.from_pretrained(checkpoint / "pretrained_model")
    frames = [steering_dataset[i] for i in range(4)]
    preprocessor, _ = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint / "pretrained_model"))
    batch = preprocessor({IMAGE: torch.stack([f[IMAGE] for f in frames])})
    assert policy.select_action(batch).shape == (4, 1)
