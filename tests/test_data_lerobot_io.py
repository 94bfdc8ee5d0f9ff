"""Metadata helpers and dataset checks (the speed-ups are tested in test_lerobot_patches.py)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from caril_policy.data.lerobot_io import dataset_problem, read_columns
from caril_policy.data.metadata import (
    build_task,
    class_histogram,
    parse_task,
    read_caril_metadata,
    write_caril_metadata,
)
from tests.test_data_support import record_small_dataset


def test_task_strings_round_trip():
    assert parse_task(build_task("town_b", "two_turn")) == ("town_b", "two_turn")
    with pytest.raises(ValueError, match="not a CARIL task"):
        parse_task("town_a mixed")
    with pytest.raises(ValueError, match="may only contain"):
        build_task("town a", "mixed")


def test_caril_metadata_round_trip_and_checks(tmp_path):
    write_caril_metadata(
        tmp_path, {"steering_scale": np.float32(2.0), "steering_range_rad": 0.5, "counts": np.arange(3)}
    )
    meta = read_caril_metadata(tmp_path)
    assert meta == {"steering_scale": 2.0, "steering_range_rad": 0.5, "counts": [0, 1, 2]}
    (tmp_path / "meta" / "caril.json").write_text(json.dumps({"steering_scale": 0, "steering_range_rad": 0.5}))
    with pytest.raises(ValueError, match="'steering_scale' must be a positive number"):
        read_caril_metadata(tmp_path)
    with pytest.raises(FileNotFoundError, match=r"caril\.json not found"):
        read_caril_metadata(tmp_path / "elsewhere")
    with pytest.raises(ValueError, match="needs 'steering_range_rad'"):
        write_caril_metadata(tmp_path, {"steering_scale": 1.0})


def test_class_histogram_uses_the_steering_conventions():
    # scale 2: 0.5 -> 1.0 (edge bin 10), -0.05 -> -0.1 (bin 4), 0.0 -> centre bin 5, 3 -> clipped to bin 10
    assert class_histogram(np.array([0.5, -0.05, 0.0, 3.0]), 2.0) == [0, 0, 0, 0, 1, 1, 0, 0, 0, 0, 2]


def test_dataset_problem_and_column_reads(tmp_path):
    root = tmp_path / "ds"
    record_small_dataset(root, speedups=True)
    assert dataset_problem(root) is None
    columns = read_columns(root, ["action", "episode_index"])
    assert columns["episode_index"].tolist() == [0] * 7 + [1] * 7 + [2] * 7
    broken = tmp_path / "broken"
    shutil.copytree(root, broken)
    next((broken / "data").glob("*/*.parquet")).unlink()
    assert "incomplete" in dataset_problem(broken)
    (broken / "meta" / "info.json").unlink()
    assert "no meta/info.json" in dataset_problem(broken)
    assert "does not exist" in dataset_problem(tmp_path / "nothing")
