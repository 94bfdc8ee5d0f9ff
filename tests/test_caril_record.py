"""The CARIL record of a dataset survives LeRobot's own ``lerobot-edit-dataset`` (real command, subprocess):
an edited copy trains with its source's steering scale, or (a dataset written before the record travelled)
is refused until ``python -m caril_policy.data.adopt`` writes the record back."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy

from caril_policy import CarilConfig
from caril_policy.caril_metadata import (
    INFO_FILE,
    caril_metadata_path,
    read_caril_metadata,
    read_dataset_record,
    write_caril_metadata,
)
from caril_policy.data import adopt
from caril_policy.sim.world import World
from caril_policy.steering import steering_scale_from_quantiles
from tests.test_data_support import write_raw_dataset

BIN = Path(sys.executable).parent
RECORDED_SCALE = 1.25  # the labels' quantiles would give 2.0
WORLD = World().to_dict()


def edit(*args: str) -> None:
    result = subprocess.run(
        [str(BIN / "lerobot-edit-dataset"), *args],
        capture_output=True, text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    """A caril-collect-schema dataset (64x64 PNG frames, CARIL task strings) recorded at scale 1.25."""
    root = tmp_path_factory.mktemp("record") / "source"
    write_raw_dataset(root, towns={"town_a": 2, "town_b": 2}, frames=6, size=(64, 64))
    write_caril_record(root)
    return root


def write_caril_record(root: Path) -> None:
    write_caril_metadata(root, {**read_caril_metadata(root), "steering_scale": RECORDED_SCALE, "world": WORLD})


# operation -> (its flags, the dataset(s) it writes under new_root)
OPERATIONS = {
    "delete_episodes": (["--operation.episode_indices=[0]"], [""]),
    "split": (['--operation.splits={"train": 0.5, "test": 0.5}'], ["train", "test"]),
    "merge": ([], [""]),
    "remove_feature": (["--operation.feature_names=['ground_truth.progress']"], [""]),
    "convert_image_to_video": (["--operation.num_workers=1"], [""]),
}


def run_operation(operation: str, source: Path, out: Path) -> list[Path]:
    flags, outputs = OPERATIONS[operation]
    if operation == "merge":
        other = out.parent / "merge_other"
        edit("--repo_id=local/src", f"--root={source}", "--new_repo_id=local/other", f"--new_root={other}",
             "--operation.type=delete_episodes", "--operation.episode_indices=[1]")  # fmt: skip
        flags = ["--operation.repo_ids=['local/src', 'local/other']", f"--operation.roots=['{source}', '{other}']"]
    edit("--repo_id=local/src", f"--root={source}", "--new_repo_id=local/edited", f"--new_root={out}",
         f"--operation.type={operation}", *flags)  # fmt: skip
    return [out / name if name else out for name in outputs]


@pytest.fixture(scope="module")
def deleted(source, tmp_path_factory) -> Path:
    """``source`` less its episode 0, by ``lerobot-edit-dataset --operation.type=delete_episodes``."""
    (edited,) = run_operation("delete_episodes", source, tmp_path_factory.mktemp("deleted") / "edited")
    return edited


def copy_of(dataset: Path, tmp_path: Path) -> Path:
    shutil.copytree(dataset, tmp_path / "edited")
    return tmp_path / "edited"


def policy_config(**overrides) -> CarilConfig:
    kwargs = {"backbone": "pilotnet", "pretrained_backbone_weights": None, "device": "cpu", "push_to_hub": False}
    return CarilConfig(**{**kwargs, **overrides})


@pytest.mark.parametrize("operation", list(OPERATIONS))
def test_lerobot_edit_dataset_keeps_the_record_and_training_takes_the_recorded_scale(operation, source, tmp_path):
    for edited in run_operation(operation, source, tmp_path / "edited"):
        assert not caril_metadata_path(edited).exists()  # LeRobot's tools do not copy meta/caril.json ...
        record = read_dataset_record(edited)  # ... but keep the action feature's info
        assert record["steering_scale"] == RECORDED_SCALE and record["steering_range_rad"] == 0.5
        assert record["world"] == WORLD
        meta = LeRobotDatasetMetadata("local/edited", root=edited)
        low, high = (float(meta.stats["action"][q][0]) for q in ("q01", "q99"))
        assert steering_scale_from_quantiles(low, high) != RECORDED_SCALE  # what a lost record would give
        policy = make_policy(policy_config(), ds_meta=meta)
        assert policy.config.steering_scale == RECORDED_SCALE
        assert policy.config.steering_range_rad == 0.5 and policy.config.world == WORLD
    # The full meta/caril.json (caril-hub card wants it) can be written back from a source with the same record.
    assert adopt.main([str(edited), "--source", str(source)]) == 0
    assert read_caril_metadata(edited)["collection"] == read_caril_metadata(source)["collection"]


def test_lerobot_train_on_an_edited_dataset_takes_the_recorded_scale(deleted, tmp_path):
    edited = deleted
    result = subprocess.run(
        [str(BIN / "lerobot-train"), "--dataset.repo_id=local/edited", f"--dataset.root={edited}",
         "--dataset.use_imagenet_stats=false", "--policy.type=caril", "--policy.backbone=pilotnet",
         "--policy.pretrained_backbone_weights=null", "--policy.device=cpu", "--policy.push_to_hub=false",
         "--steps=2", "--save_freq=2", "--batch_size=4", "--num_workers=0", f"--output_dir={tmp_path / 'run'}"],
        capture_output=True, text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    config = json.loads((tmp_path / "run/checkpoints/last/pretrained_model/config.json").read_text())
    assert config["steering_scale"] == RECORDED_SCALE and config["steering_range_rad"] == 0.5
    assert config["world"] == WORLD


def strip_info_record(root: Path) -> None:
    """What a dataset written before the record travelled in meta/info.json looks like."""
    info = json.loads((root / INFO_FILE).read_text())
    del info["features"]["action"]["info"]
    (root / INFO_FILE).write_text(json.dumps(info, indent=4))


def test_an_edited_dataset_without_any_record_is_refused_until_adopted(source, deleted, tmp_path, capsys):
    edited = copy_of(deleted, tmp_path)
    strip_info_record(edited)
    assert read_dataset_record(edited) is None
    meta = LeRobotDatasetMetadata("local/edited", root=edited)
    with pytest.raises(ValueError, match=r"was recorded by CARIL \(its columns ground_truth\.") as error:
        make_policy(policy_config(), ds_meta=meta)
    assert f"python -m caril_policy.data.adopt {edited} --source <original dataset>" in str(error.value)
    assert "\n" not in str(error.value)
    # An explicit scale is the user's choice.
    assert make_policy(policy_config(steering_scale=3.0), ds_meta=meta).config.steering_scale == 3.0

    assert adopt.main([str(edited), "--source", str(source)]) == 0
    assert "steering_scale 1.25, steering_range_rad 0.5" in capsys.readouterr().out
    adopted = read_caril_metadata(edited)
    assert adopted["frames"] == meta.total_frames and adopted["adopted_from"]["frames"] == 24
    assert "class_histogram" not in adopted  # the source's label statistics describe other frames
    assert make_policy(policy_config(), ds_meta=meta).config.steering_scale == RECORDED_SCALE
    assert read_dataset_record(edited)["world"] == WORLD  # and the record travels from now on
    with pytest.raises(SystemExit):
        adopt.main([str(edited), "--source", str(source)])
    assert "already has its meta/caril.json; nothing to adopt" in capsys.readouterr().err


def test_adopt_refuses_a_source_of_another_shape_and_a_source_without_record(source, deleted, tmp_path, capsys):
    other = tmp_path / "other"
    write_raw_dataset(other, towns={"town_a": 1}, frames=4, size=(64, 64), caril=False)
    with pytest.raises(SystemExit):
        adopt.main([str(other), "--source", str(other)])
    assert f"--source {other} holds no CARIL record" in capsys.readouterr().err
    edited = copy_of(deleted, tmp_path)
    strip_info_record(edited)
    info = json.loads((edited / INFO_FILE).read_text())
    info["fps"] = 5
    (edited / INFO_FILE).write_text(json.dumps(info, indent=4))
    with pytest.raises(SystemExit):
        adopt.main([str(edited), "--source", str(source)])
    assert "DATASET has fps 5, --source 10: not made from it" in capsys.readouterr().err


def test_caril_json_and_info_record_disagreeing_is_refused(source, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(source, copy)
    meta = json.loads(caril_metadata_path(copy).read_text())
    caril_metadata_path(copy).write_text(json.dumps({**meta, "steering_scale": 4.0}))
    with pytest.raises(ValueError, match=r"disagree on 'steering_scale' \(4\.0 vs 1\.25\)"):
        make_policy(policy_config(), ds_meta=LeRobotDatasetMetadata("local/copy", root=copy))


def test_lerobot_refuses_to_merge_datasets_recorded_with_other_steering_units(source, deleted, tmp_path):
    other = copy_of(deleted, tmp_path)
    write_caril_metadata(other, {**read_dataset_record(other), "steering_scale": 2.0})
    result = subprocess.run(
        [str(BIN / "lerobot-edit-dataset"), "--repo_id=local/m", "--new_repo_id=local/m",
         f"--new_root={tmp_path / 'm'}", "--operation.type=merge", "--operation.repo_ids=['local/src', 'local/other']",
         f"--operation.roots=['{source}', '{other}']"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode != 0 and "Same features is expected" in result.stderr
