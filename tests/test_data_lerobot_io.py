"""The LeRobot speed-ups change nothing but speed; metadata helpers; dataset checks."""

from __future__ import annotations

import json
import shutil

import datasets
import datasets.features.features as features_module
import numpy as np
import pyarrow.parquet as pq
import pytest
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.aggregate import aggregate_datasets

from caril_policy.data.lerobot_io import (
    cache_task_index,
    dataset_problem,
    hf_datasets_cache,
    lerobot_speedups,
    read_columns,
)
from caril_policy.data.metadata import (
    build_task,
    class_histogram,
    parse_task,
    raw_features,
    read_caril_metadata,
    write_caril_metadata,
)
from tests.test_data_support import frame_image


def _record(root, speedups: bool):
    """Three episodes of two tasks written by LeRobot, with or without the speed-ups."""
    features = raw_features((16, 24), "front")

    def write():
        ds = LeRobotDataset.create("local/x", fps=10, features=features, root=root, use_videos=False)
        if speedups:
            cache_task_index(ds.meta)
        for episode, town in enumerate(("town_a", "town_b", "town_a")):
            for t in range(7):
                frame = {
                    key: np.full(ft["shape"], 0.1 * t + episode, dtype=np.float32)
                    for key, ft in features.items()
                    if ft["dtype"] == "float32"
                }
                frame["observation.images.front"] = frame_image(episode, t)
                frame["task"] = build_task(town, "mixed")
                ds.add_frame(frame)
            ds.save_episode()
        ds.finalize()

    if speedups:
        with lerobot_speedups():
            write()
    else:
        write()


def _tables(root):
    data = pq.read_table(sorted((root / "data").glob("*/*.parquet")))
    episodes = pq.read_table(sorted((root / "meta" / "episodes").glob("*/*.parquet")))
    return data, episodes


def test_speedups_write_the_same_dataset(tmp_path):
    _record(tmp_path / "plain", speedups=False)
    _record(tmp_path / "fast", speedups=True)
    (plain_data, plain_eps), (fast_data, fast_eps) = _tables(tmp_path / "plain"), _tables(tmp_path / "fast")
    assert plain_data.equals(fast_data)  # image bytes included
    assert plain_eps.equals(fast_eps)
    assert plain_data.column("task_index").to_pylist() == [0] * 7 + [1] * 7 + [0] * 7
    for name in ("info.json", "stats.json"):
        assert (tmp_path / "plain" / "meta" / name).read_text() == (tmp_path / "fast" / "meta" / name).read_text()
    # LeRobot's functions are back after the block
    import lerobot.datasets.io_utils as io_utils

    assert io_utils.embed_images.__module__ == "lerobot.datasets.io_utils"
    assert features_module.Features.__init__ is not None


def test_speedups_aggregate_the_same_dataset(tmp_path):
    _record(tmp_path / "a", speedups=True)
    _record(tmp_path / "b", speedups=True)
    roots = [tmp_path / "a", tmp_path / "b"]
    aggregate_datasets(["x/a", "x/b"], "x/plain", roots=roots, aggr_root=tmp_path / "plain")
    with lerobot_speedups(), hf_datasets_cache(tmp_path / "cache"):
        aggregate_datasets(["x/a", "x/b"], "x/fast", roots=roots, aggr_root=tmp_path / "fast")
    assert not (tmp_path / "cache").exists()
    (plain_data, plain_eps), (fast_data, fast_eps) = _tables(tmp_path / "plain"), _tables(tmp_path / "fast")
    assert plain_data.equals(fast_data) and plain_eps.equals(fast_eps)
    assert len(LeRobotDataset("x/fast", root=tmp_path / "fast")) == 42


def test_linear_features_init_builds_the_same_features(tmp_path):
    _record(tmp_path / "ds", speedups=False)
    schema = pq.read_schema(next((tmp_path / "ds" / "meta" / "episodes").glob("*/*.parquet")))
    plain = datasets.Features.from_arrow_schema(schema)
    with lerobot_speedups():
        fast = datasets.Features.from_arrow_schema(schema)
        nested = datasets.Features({"a": [datasets.Value("int32")], "img": datasets.Image()})
    assert dict(plain) == dict(fast) and plain._column_requires_decoding == fast._column_requires_decoding
    assert isinstance(nested["a"], datasets.List) and nested._column_requires_decoding == {"a": False, "img": True}
    assert len(plain) > 50  # the many-column case the fix is for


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
    _record(tmp_path / "ds", speedups=True)
    root = tmp_path / "ds"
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
