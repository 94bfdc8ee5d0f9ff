"""Bad inputs (issue 22's twelve cases), each driven as a user would: refused before any work in one line naming
the flag, file or value and what to do, or handled correctly; nothing left that looks finished, no data lost."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.datasets import LeRobotDataset
from safetensors.torch import save_file
from torchvision.models import resnet18

from caril_policy import CarilConfig, CarilPolicy, cli_support
from caril_policy.cli_support import BrokenFileError, ConfigError
from caril_policy.data.collect import cli as collect
from caril_policy.data.hub import cli as hub
from caril_policy.data.hub import pulls, transfer
from caril_policy.data.prepare import cli as prepare
from caril_policy.dataset_check import check_training_dataset
from caril_policy.evaluation import cli as eval_cli
from caril_policy.evaluation.closed_loop.job_pool import Job, run_jobs
from caril_policy.evaluation.offline import calibrate, temperature
from caril_policy.sim import World
from tests.synthetic import pilotnet_policy, write_steering_dataset

BIN = Path(sys.executable).parent
IMAGE = "observation.images.front"
OFFLINE = {"HF_HUB_OFFLINE": "1"}


def command(name: str, *args, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """Run one of the installed console scripts (``lerobot-train``, ``lerobot-eval``, ...) as a user would."""
    return subprocess.run(
        [str(BIN / name), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, **OFFLINE, **(env or {})},
    )


def save_checkpoint(path: Path, *, steering_scale: float = 2.0, world: World | None = None) -> Path:
    """An untrained pilotnet policy saved as lerobot-train saves one (config, weights, processors), with a world."""
    world = world or World()
    policy, *processors = pilotnet_policy(IMAGE)
    policy.config.steering_scale = steering_scale
    policy.config.steering_range_rad = world.steering_range
    policy.config.world = world.to_dict()
    for part in (policy, *processors):
        part.save_pretrained(path)
    return path


def truncate(path: Path, keep: int) -> None:
    path.write_bytes(path.read_bytes()[:keep])


# ----------------------------------------------------------------------------------------------
# lerobot-train: the user sees `error: <one line>` (exit code 1) before any work


CARIL_TRAIN_FLAGS = (  # a small CARIL policy that trains on a CPU without downloads
    "--policy.type=caril",
    "--policy.backbone=pilotnet",
    "--policy.pretrained_backbone_weights=null",
    "--policy.push_to_hub=false",
    "--policy.device=cpu",
)


def lerobot_train(tmp_path: Path, *flags: str, env: dict[str, str] | None = None) -> str:
    """lerobot-train with a CARIL pilotnet policy and ``flags``; asserts it was refused before any work
    (exit code 1, no traceback, no output directory, no dataset loaded) and returns its one error line."""
    started = time.perf_counter()
    result = command(
        "lerobot-train",
        *CARIL_TRAIN_FLAGS,
        "--steps=2",
        "--batch_size=2",
        "--num_workers=0",
        f"--output_dir={tmp_path / 'out'}",
        *flags,
        env=env,
    )
    assert result.returncode == 1, result.stderr[-3000:]
    assert "Traceback" not in result.stderr and "Could not decode" not in result.stderr, result.stderr[-3000:]
    assert "Creating dataset" not in result.stderr  # refused before LeRobot loads the dataset
    assert not (tmp_path / "out").exists()
    assert time.perf_counter() - started < 120
    errors = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1, result.stderr[-3000:]
    return errors[0]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> LeRobotDataset:
    """2 episodes x 4 frames of 64x64 stripes (front camera), scale 2."""
    return write_steering_dataset(tmp_path_factory.mktemp("bad_input") / "ok", episodes=2, frames=4)


# 1. NaN and other non-finite float fields


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"steering_scale": math.nan}, "--policy.steering_scale must be a finite number, got nan"),
        ({"classification_loss_weight": math.nan}, "--policy.classification_loss_weight must be a finite number"),
        ({"correction_entropy_threshold": math.nan}, "--policy.correction_entropy_threshold must be a finite"),
        ({"steering_range_rad": math.nan}, "--policy.steering_range_rad must be a finite number, got nan"),
        ({"optimizer_lr": math.inf}, "--policy.optimizer_lr must be a finite number, got inf"),
        ({"dropout": math.nan}, "--policy.dropout must be a finite number"),
        ({"correction_entropy_threshold": -5.0}, "--policy.correction_entropy_threshold must be >= 0, got -5.0"),
        ({"steering_range_rad": -0.5}, "--policy.steering_range_rad must be positive"),
        ({"optimizer_lr_decay_rate": 0.0}, r"--policy.optimizer_lr_decay_rate must be in \(0, 1\]"),
    ],
)
def test_every_float_field_must_be_finite_and_in_range(overrides, message):
    with pytest.raises(ConfigError, match=message):
        CarilConfig(backbone="pilotnet", pretrained_backbone_weights=None, **overrides)


def test_a_nan_float_flag_is_refused_by_lerobot_train_in_one_line(dataset, tmp_path):
    line = lerobot_train(
        tmp_path, "--dataset.repo_id=local/x", f"--dataset.root={dataset.root}", "--policy.steering_scale=nan"
    )
    assert line == "error: --policy.steering_scale must be a finite number, got nan"


# 2. images of the wrong value range or dtype, steering outside the action range


def test_images_as_floats_in_0_255_are_refused_naming_the_feature_and_uint8_are_converted():
    policy, preprocessor, _ = pilotnet_policy(IMAGE)
    image = torch.rand(3, 64, 64)
    with pytest.raises(ValueError, match=rf"{IMAGE}: float images must be in \[0, 1\].*got values from .* to 2"):
        policy.select_action(preprocessor({IMAGE: image * 255}))
    as_uint8 = (image * 255).round().to(torch.uint8)
    expected = policy.select_action(preprocessor({IMAGE: as_uint8.float() / 255}))
    assert torch.equal(policy.select_action(preprocessor({IMAGE: as_uint8})), expected)
    with pytest.raises(ValueError, match=rf"{IMAGE}: the policy takes float images in \[0, 1\] or uint8 images"):
        policy.select_action(preprocessor({IMAGE: as_uint8.to(torch.int32)}))


def test_steering_is_bounded_to_the_range_the_policy_was_trained_on():
    policy, preprocessor, _ = pilotnet_policy(IMAGE)  # steering_scale 1: action range [-1, 1]
    torch.nn.init.constant_(policy.model.regression_head[-1].bias, 40.0)  # a regression far outside it
    observation = preprocessor({IMAGE: torch.rand(3, 64, 64)})
    for correction in (True, False):
        assert policy.select_action(observation, correction=correction).abs().max() <= 1.0


# 3. caril-eval over runs of different steering scales or worlds


def test_caril_eval_refuses_runs_of_different_steering_scales_and_names_differing_world_fields(tmp_path, capsys):
    a = save_checkpoint(tmp_path / "a" / "pretrained_model", steering_scale=2.0)
    b = save_checkpoint(tmp_path / "b" / "pretrained_model", steering_scale=4.0)
    fast = save_checkpoint(tmp_path / "fast" / "pretrained_model", world=World(speed=12.0))
    args = ["--arms", "ensemble", "--conditions", "nominal", "--output", str(tmp_path / "eval")]
    with pytest.raises(SystemExit) as exit_info:
        eval_cli.main(["--checkpoint", str(a), "--checkpoint", str(b), *args])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert f"the checkpoints have different steering scales ({a}: 2, {b}: 4)" in err and "each run on its own" in err
    with pytest.raises(SystemExit):
        eval_cli.main(["--checkpoint", str(a), "--checkpoint", str(fast), *args])
    err = capsys.readouterr().err
    assert f"trained for different worlds: speed {World().speed!r} in {a} vs 12.0 in {fast}; evaluate" in err
    assert "World(" not in err
    assert not (tmp_path / "eval").exists() and not (tmp_path / "eval.partial").exists()


# 4. caril-calibrate on a validation set that cannot fit a temperature


@pytest.mark.parametrize(
    ("frames", "constant", "message"),
    [
        (1, False, "has 1 frame(s); temperature scaling needs at least 50"),
        (64, True, "frames are of one steering class"),
    ],
)
def test_caril_calibrate_refuses_a_validation_set_that_cannot_fit_a_temperature(
    tmp_path, capsys, frames, constant, message
):
    checkpoint = save_checkpoint(tmp_path / "ckpt")
    before = (checkpoint / "config.json").read_text()
    data = write_steering_dataset(tmp_path / "val", episodes=1, frames=frames)
    if constant:  # every label in one bin: the same steering everywhere
        data = _constant_steering_copy(data.root, tmp_path / "constant")
    with pytest.raises(SystemExit) as exit_info:
        calibrate.main(["--checkpoint", str(checkpoint), "--dataset", str(data.root), "--write"])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err
    assert (checkpoint / "config.json").read_text() == before  # nothing written


def _constant_steering_copy(root: Path, out: Path) -> LeRobotDataset:
    import pyarrow as pa
    import pyarrow.parquet as pq

    shutil.copytree(root, out)
    for path in (out / "data").glob("*/*.parquet"):
        table = pq.read_table(path)
        column = table.schema.get_field_index("action")
        constant = pa.array([0.0] * table.num_rows, type=table.schema.field("action").type)
        pq.write_table(table.set_column(column, "action", constant), path)
    return LeRobotDataset("local/constant", root=out)


def test_a_temperature_at_the_search_bound_is_never_written():
    assert "is the search's bound" in temperature.fit_problem(0.05) and "nothing written" in temperature.fit_problem(
        20.0
    )
    assert temperature.fit_problem(1.3) is None


# 5. caril-hub pull --overwrite offline keeps the old dataset


@pytest.fixture
def offline(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_OFFLINE", True)


def test_a_failed_pull_overwrite_keeps_the_existing_dataset(dataset, tmp_path, offline, capsys):
    root = tmp_path / "pulled"
    shutil.copytree(dataset.root, root)
    pulls.record_pull(root, "user/caril-raw", "v3.0")
    before = {p: p.read_bytes() for p in root.rglob("*") if p.is_file()}
    assert hub.main(["pull", "--repo-id", "user/other", "--root", str(root), "--overwrite"]) == 1
    assert "cannot reach the Hub" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in root.rglob("*") if p.is_file()} == before  # not a byte lost
    assert not transfer.staging_root(root).exists()


# 6. two caril-collect runs into one --output


COLLECT = ["--towns", "town_a", "--routes", "straight,one_turn", "--episodes", "3", "--max-steps", "60",
           "--image-size", "32", "--pilot-episodes", "1", "--seed", "7", "--workers", "1"]  # fmt: skip


def test_a_second_caril_collect_into_a_running_ones_output_is_refused_as_running(tmp_path, capsys):
    out = tmp_path / "raw"
    first = subprocess.Popen(
        [sys.executable, "-m", "caril_policy.data.collect.cli", "--output", str(out), *COLLECT],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while not (collect.staging_dir_for(out) / "plan.json").is_file():  # the first is recording
            assert first.poll() is None and time.monotonic() < deadline, first.communicate()[1][-2000:]
            time.sleep(0.2)
        for extra in ([], ["--resume"], ["--overwrite"]):
            with pytest.raises(SystemExit) as exit_info:
                collect.main(["--output", str(out), *COLLECT, *extra])
            err = capsys.readouterr().err
            assert exit_info.value.code == 2
            assert f"--output {out} is being written right now by another caril-collect (pid {first.pid})" in err
            assert "interrupted" not in err
        _, stderr = first.communicate(timeout=300)
    finally:
        first.kill()
    assert first.returncode == 0, stderr[-2000:]
    assert LeRobotDataset("local/raw", root=out).meta.total_episodes == 6  # the first run's output, complete
    assert not collect.staging_dir_for(out).exists() and not (tmp_path / "raw.lock").exists()


# 7. the paper's tables only from the paper condition: tests/test_pipeline.py::
# test_without_the_paper_condition_no_paper_tables_are_claimed (it needs the pipeline's trained runs)


# 8. a truncated model.safetensors


def test_a_truncated_model_safetensors_is_named_by_every_loader(tmp_path):
    checkpoint = save_checkpoint(tmp_path / "run" / "pretrained_model")
    weights = checkpoint / "model.safetensors"
    truncate(weights, weights.stat().st_size // 2)
    with pytest.raises(BrokenFileError, match=f"{weights} is damaged .*copy it again or use another checkpoint"):
        CarilPolicy.from_pretrained(checkpoint)
    result = command("caril-eval", "--checkpoint", checkpoint, "--output", tmp_path / "eval", "--conditions", "nominal")
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1].startswith(f"caril-eval: {weights} is damaged")
    result = command(
        "lerobot-eval", f"--policy.path={checkpoint}", "--env.type=caril_driving", f"--output_dir={tmp_path / 'out'}"
    )
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert f"error: --policy.path: {weights} is damaged" in result.stderr
    assert not (tmp_path / "eval").exists() and not (tmp_path / "out").exists()


# 9. a truncated or deleted parquet file


def test_a_truncated_data_file_is_named_by_caril_prepare_and_lerobot_train(dataset, tmp_path, capsys):
    damaged = tmp_path / "damaged"
    shutil.copytree(dataset.root, damaged)
    data_file = next((damaged / "data").glob("*/*.parquet"))
    truncate(data_file, 3000)
    with pytest.raises(SystemExit) as exit_info:
        prepare.main(["--input", str(damaged), "--output", str(tmp_path / "prepared")])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and f"--input: {data_file} is damaged" in err and "copy or download" in err
    assert err.strip().splitlines()[-1].startswith("caril-prepare: error: --input: ")  # argparse's usage, one line
    assert "pyarrow" not in err and not (tmp_path / "prepared").exists()
    line = lerobot_train(tmp_path, "--dataset.repo_id=local/x", f"--dataset.root={damaged}")
    assert line.startswith(f"error: --dataset.root={damaged}: {data_file} is damaged")


def test_a_deleted_data_file_is_named_by_lerobot_train_not_blamed_on_the_hub(dataset, tmp_path):
    partial = tmp_path / "partial"
    shutil.copytree(dataset.root, partial)
    next((partial / "data").glob("*/*.parquet")).unlink()
    line = lerobot_train(tmp_path, "--dataset.repo_id=local/x", f"--dataset.root={partial}")
    assert f"{partial} is incomplete: 1 data file(s) missing, e.g. data/chunk-000/file-000.parquet" in line
    assert "the Hub is offline (HF_HUB_OFFLINE=1)" in line and "copy the dataset there again" in line


# 10. lerobot-train on a dataset CARIL cannot use


@pytest.fixture(scope="module")
def no_camera(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("no_camera") / "state_only"
    features = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": None},
        "action": {"dtype": "float32", "shape": (1,), "names": None},
    }
    data = LeRobotDataset.create("local/state_only", fps=10, features=features, root=root, use_videos=False)
    for value in np.linspace(-0.5, 0.5, 4, dtype=np.float32):
        data.add_frame({"observation.state": np.full(2, value), "action": np.full(1, value), "task": "drive"})
    data.save_episode()
    data.finalize()
    return root


def test_lerobot_train_refuses_a_dataset_without_a_camera_in_one_line(no_camera, tmp_path):
    line = lerobot_train(tmp_path, "--dataset.repo_id=local/x", f"--dataset.root={no_camera}")
    assert line.startswith(f"error: --dataset.root={no_camera}: the CARIL policy cannot train on this dataset: CARIL")
    assert "no image feature was given" in line


@pytest.mark.parametrize(
    ("kind", "message"),
    [
        ("small", "images of 40x40 are too small for pilotnet"),
        ("missing_weights", "backbone weights file /nowhere/resnet18.pth does not exist"),
        ("damaged_weights", "is unreadable"),
        ("resnet18_weights", "are not resnet50 weights \\(--policy.backbone\\): 24 of its 320 tensors"),
        ("two_cameras", "several image features"),
        ("two_dimensional_action", "the action must be 1-dimensional steering"),
    ],
)
def test_the_dataset_check_names_what_caril_cannot_use(tmp_path, kind, message):
    """:func:`check_training_dataset`, which lerobot-train runs before any work, on each kind of dataset."""
    image = {"dtype": "image", "shape": (64, 64, 3), "names": ["height", "width", "channels"]}
    features = {IMAGE: image, "action": {"dtype": "float32", "shape": (1,), "names": None}}
    config = CarilConfig(backbone="pilotnet", pretrained_backbone_weights=None, device="cpu")
    if kind == "small":
        features[IMAGE] = {**image, "shape": (40, 40, 3)}
    elif kind == "missing_weights":
        config = CarilConfig(backbone="resnet18", pretrained_backbone_weights="/nowhere/resnet18.pth", device="cpu")
    elif kind == "damaged_weights":
        (tmp_path / "w.pth").write_bytes(b"not a state dict")
        config = CarilConfig(backbone="resnet18", pretrained_backbone_weights=str(tmp_path / "w.pth"), device="cpu")
    elif kind == "resnet18_weights":
        save_file(resnet18().state_dict(), tmp_path / "resnet18.safetensors")
        weights = str(tmp_path / "resnet18.safetensors")
        config = CarilConfig(backbone="resnet50", pretrained_backbone_weights=weights, device="cpu")
    elif kind == "two_cameras":  # several, none of them the front one
        features = {"observation.images.left": image, "observation.images.rear": image, "action": features["action"]}
    else:
        features["action"] = {**features["action"], "shape": (2,)}
    with pytest.raises((ValueError, FileNotFoundError), match=message):
        check_training_dataset(config, features)
    check_training_dataset(CarilConfig(backbone="pilotnet", pretrained_backbone_weights=None), {  # a usable one
        IMAGE: image, "action": {"dtype": "float32", "shape": (1,), "names": None}})  # fmt: skip


# 11. caril-eval --seed -1, a killed worker


def test_caril_eval_refuses_a_negative_seed(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        eval_cli.main(["--seed", "-1", "--output", str(tmp_path / "eval")])
    assert exit_info.value.code == 2 and "--seed must be at least 0, got -1" in capsys.readouterr().err
    assert not (tmp_path / "eval").exists() and not (tmp_path / "eval.partial").exists()


class _DiesWhenUnpickled:
    """A worker's context whose unpickling ends the worker process, as a kill would."""

    def __reduce__(self):
        return (os._exit, (9,))


def test_a_dead_evaluation_worker_ends_in_one_sentence_saying_what_to_do(tmp_path, capsys):
    """The pool's part of the sentence; caril-eval adds how many finished jobs are kept and to run the same
    command again (tests/test_ray.py::test_caril_eval_with_a_killed_pool_worker_keeps_the_finished_jobs_...)."""
    jobs = [Job(i, f"run_{i}", "regression", f"run_{i}", keep=False) for i in range(2)]
    contexts = {job.source: _DiesWhenUnpickled() for job in jobs}

    def main(argv):
        run_jobs(jobs, contexts, None, "final", tmp_path, workers=2, finished=lambda *_: None)
        return 0

    assert cli_support.run_command("caril-eval", main, []) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert err.startswith("caril-eval: an evaluation worker process died (killed, or out of memory; fewer --workers ")
    assert "need less) after 0 of 2 arm x run jobs" in err


# 12. lerobot-train with a Hub repo id while offline


def test_lerobot_train_with_an_offline_hub_repo_id_ends_in_one_line(tmp_path):
    line = lerobot_train(tmp_path, "--dataset.repo_id=someone/not-downloaded", env={"HF_LEROBOT_HOME": str(tmp_path)})
    assert line == (
        f"error: --dataset.repo_id=someone/not-downloaded: no local dataset at {tmp_path / 'someone/not-downloaded'} "
        "and the Hub is offline (HF_HUB_OFFLINE=1), so LeRobot cannot download it; unset HF_HUB_OFFLINE to download "
        "it, or pass --dataset.root=<a local LeRobot dataset>"
    )


def test_lerobot_train_with_an_unreachable_hub_ends_in_one_line(tmp_path):
    """Not marked offline, the Hub is only found unreachable by the download itself: one line, nothing written."""
    result = command(
        "lerobot-train",
        *CARIL_TRAIN_FLAGS,
        "--dataset.repo_id=someone/nothing",
        f"--output_dir={tmp_path / 'out'}",
        env={"HF_HUB_OFFLINE": "0", "HF_ENDPOINT": "http://127.0.0.1:9", "HF_LEROBOT_HOME": str(tmp_path / "home")},
    )  # fmt: skip  (port 9, discard: nothing listens on 127.0.0.1, so no request leaves the machine)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr[-3000:]
    assert (
        result.stderr.strip()
        .splitlines()[-1]
        .startswith("error: --dataset.repo_id=someone/nothing: cannot get the dataset from the Hub (")
    )
    assert not (tmp_path / "out").exists()
