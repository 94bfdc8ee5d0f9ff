"""caril-prepare on a small real raw-schema dataset: balance, split by episode, flip, provenance, stats."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from lerobot.datasets import LeRobotDataset

from caril_policy.data.metadata import (
    ACTION_KEY,
    EXECUTED_ACTION_KEY,
    LANE_KEY,
    POSE_KEY,
    SOURCE_EPISODE_KEY,
    SOURCE_FLIPPED_KEY,
    SOURCE_FRAME_KEY,
    parse_task,
    read_caril_metadata,
)
from caril_policy.data.prepare import cli as prepare
from caril_policy.steering import bin_edges, mirror_bin, steering_labels
from tests.test_data_support import RANGE_RAD, SCALE, decode_png, frame_image, read_table, write_raw_dataset

IMAGE = "observation.images.front"
EDGES = bin_edges(11)


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    root = tmp_path_factory.mktemp("prep") / "raw"
    write_raw_dataset(root)
    return root


@pytest.fixture(scope="module")
def prepared(raw, tmp_path_factory):
    out = tmp_path_factory.mktemp("prep_out") / "prepared"
    assert prepare.main(["--input", str(raw), "--output", str(out), "--seed", "3"]) == 0
    return out


def _labels(action):
    return steering_labels(torch.from_numpy(np.asarray(action, dtype=np.float32)), SCALE, EDGES).numpy()


def _source_towns(raw):
    ds = LeRobotDataset("local/raw", root=raw)
    return {
        int(e): parse_task(t[0])[0]
        for e, t in zip(ds.meta.episodes["episode_index"], ds.meta.episodes["tasks"], strict=True)
    }


def test_outputs_are_two_lerobot_datasets_with_provenance(prepared):
    for split in ("train", "test"):
        ds = LeRobotDataset(f"local/raw_prepared_{split}", root=prepared / split)
        assert ds.meta.fps == 10
        for key in (SOURCE_EPISODE_KEY, SOURCE_FRAME_KEY, SOURCE_FLIPPED_KEY):
            assert key in ds.meta.features
        assert tuple(ds.meta.features[IMAGE]["shape"]) == (16, 24, 3)
        item = ds[0]
        assert item[IMAGE].shape == (3, 16, 24)
    summary = json.loads((prepared / "summary.json").read_text())
    assert set(summary["splits"]) == {"train", "test"}


def test_balance_caps_each_class_per_town(raw, prepared):
    source = read_table(raw, ["index", "episode_index", ACTION_KEY]).to_pydict()
    towns = _source_towns(raw)
    summary = json.loads((prepared / "summary.json").read_text())
    kept = []
    for split in ("train", "test"):
        table = read_table(prepared / split, [SOURCE_EPISODE_KEY, SOURCE_FLIPPED_KEY, ACTION_KEY]).to_pydict()
        kept += [
            (towns[e], a)
            for e, f, a in zip(table[SOURCE_EPISODE_KEY], table[SOURCE_FLIPPED_KEY], table[ACTION_KEY], strict=True)
            if not f
        ]
    for town in ("town_a", "town_b"):
        n_town = sum(1 for e in source["episode_index"] if towns[e] == town)
        cap = math.ceil(n_town / 11)  # the documented default rule
        assert summary["caps_per_town"][town] == cap
        counts = np.bincount(_labels([a for t, a in kept if t == town]), minlength=11)
        before = np.bincount(
            _labels([a for e, a in zip(source["episode_index"], source[ACTION_KEY], strict=True) if towns[e] == town]),
            minlength=11,
        )
        assert counts.max() <= cap
        assert (counts == np.minimum(before, cap)).all()  # classes under the cap keep every frame
        assert before.max() > cap  # the centre class really was cut


def test_explicit_cap(raw, tmp_path):
    out = tmp_path / "capped"
    assert prepare.main(["--input", str(raw), "--output", str(out), "--max-per-bin", "5", "--flip", "none"]) == 0
    for split in ("train", "test"):
        counts = json.loads((out / "summary.json").read_text())["splits"][split]["histogram_after"]
        assert max(counts) <= 5 * 2  # two towns feed the train split, one the test split


def test_split_is_by_episode_and_follows_the_towns(raw, prepared):
    towns = _source_towns(raw)
    episodes = {}
    for split in ("train", "test"):
        table = read_table(prepared / split, [SOURCE_EPISODE_KEY, "episode_index", SOURCE_FLIPPED_KEY]).to_pydict()
        episodes[split] = set(table[SOURCE_EPISODE_KEY])
        # every output episode holds frames of one source episode, all flipped or none
        by_output = {}
        for out_ep, src, flipped in zip(
            table["episode_index"], table[SOURCE_EPISODE_KEY], table[SOURCE_FLIPPED_KEY], strict=True
        ):
            by_output.setdefault(out_ep, set()).add((src, flipped))
        assert all(len(v) == 1 for v in by_output.values())
    assert not episodes["train"] & episodes["test"]
    assert {towns[e] for e in episodes["test"]} == {"town_b"}
    assert {e for e, t in towns.items() if t == "town_a"} <= episodes["train"]
    town_b = [e for e, t in towns.items() if t == "town_b"]
    assert len(episodes["test"]) == round(0.4 * len(town_b)) == 2


def test_flipped_frames_are_mirrored(raw, prepared):
    table = read_table(prepared / "train").to_pylist()
    originals = {(r[SOURCE_EPISODE_KEY], r[SOURCE_FRAME_KEY]): r for r in table if not r[SOURCE_FLIPPED_KEY]}
    flipped = [r for r in table if r[SOURCE_FLIPPED_KEY]]
    assert len(flipped) == len(originals) > 0
    mirrored_classes = 0
    for row in flipped:
        source = originals[(row[SOURCE_EPISODE_KEY], row[SOURCE_FRAME_KEY])]
        image, source_image = decode_png(row[IMAGE]["bytes"]), decode_png(source[IMAGE]["bytes"])
        assert np.array_equal(image, source_image[:, ::-1])
        assert np.array_equal(source_image, frame_image(row[SOURCE_EPISODE_KEY], row[SOURCE_FRAME_KEY]))
        assert row[ACTION_KEY] == -source[ACTION_KEY]
        assert row[EXECUTED_ACTION_KEY] == -source[EXECUTED_ACTION_KEY]
        assert row[LANE_KEY] == [-v for v in source[LANE_KEY]]
        assert row[POSE_KEY] == source[POSE_KEY]  # the source world is not mirrored
        c, c_flip = _labels([source[ACTION_KEY]])[0], _labels([row[ACTION_KEY]])[0]
        scaled = abs(source[ACTION_KEY]) * SCALE
        if all(abs(scaled - abs(float(e))) > 1e-4 for e in EDGES):  # away from inner edges
            assert c_flip == mirror_bin(torch.tensor(c), 11).item() == 10 - c
            mirrored_classes += 1
    assert mirrored_classes > 10
    # the test split (default --flip train) has no mirrored copies
    test = read_table(prepared / "test", [SOURCE_FLIPPED_KEY]).to_pydict()
    assert not any(test[SOURCE_FLIPPED_KEY])


def test_stats_are_recomputed_and_caril_json_is_carried(raw, prepared):
    train = LeRobotDataset("local/raw_prepared_train", root=prepared / "train")
    action = np.asarray(read_table(prepared / "train", [ACTION_KEY]).column(ACTION_KEY).to_pylist(), dtype=np.float32)
    stats = train.meta.stats[ACTION_KEY]
    assert int(stats["count"][0]) == len(action) == train.meta.total_frames
    assert stats["mean"][0] == pytest.approx(action.mean(), abs=1e-6)
    assert stats["mean"][0] == pytest.approx(0.0, abs=1e-6)  # mirrored copies make train symmetric
    assert stats["min"][0] == pytest.approx(-stats["max"][0])
    raw_stats = LeRobotDataset("local/raw", root=raw).meta.stats[ACTION_KEY]
    assert int(raw_stats["count"][0]) != int(stats["count"][0])
    for split in ("train", "test"):
        caril = read_caril_metadata(prepared / split)
        assert caril["steering_scale"] == SCALE and caril["steering_range_rad"] == RANGE_RAD
        assert caril["kind"] == "prepared" and caril["split"] == split
        assert sum(caril["class_histogram"]) == caril["frames"]
        assert caril["preprocessing"]["seed"] == 3
        assert caril["preprocessing"]["max_per_bin_rule"].startswith("default")


def test_same_seed_same_selection(raw, prepared, tmp_path):
    out = tmp_path / "again"
    assert prepare.main(["--input", str(raw), "--output", str(out), "--seed", "3"]) == 0
    for split in ("train", "test"):
        a = read_table(prepared / split, [SOURCE_EPISODE_KEY, SOURCE_FRAME_KEY, SOURCE_FLIPPED_KEY]).to_pydict()
        b = read_table(out / split, [SOURCE_EPISODE_KEY, SOURCE_FRAME_KEY, SOURCE_FLIPPED_KEY]).to_pydict()
        assert a == b


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--train-towns", "town_z"], "unknown town(s) town_z"),
        (["--train-towns", "town_a,town_b"], "named in both --train-towns and --split-towns"),
        (["--test-fraction", "0"], "--test-fraction must be in (0, 1)"),
        (["--test-fraction", "1.0"], "--test-fraction must be in (0, 1)"),
        (["--max-per-bin", "0"], "--max-per-bin must be positive"),
        (["--split-towns", ""], "--split-towns is empty"),
    ],
)
def test_bad_arguments(raw, tmp_path, capsys, extra, message):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_info:
        prepare.main(["--input", str(raw), "--output", str(out), *extra])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_bad_inputs_and_outputs(raw, prepared, tmp_path, capsys):
    def error(*argv):
        with pytest.raises(SystemExit):
            prepare.main(list(argv))
        return capsys.readouterr().err

    assert "does not exist" in error("--input", str(tmp_path / "nope"), "--output", str(tmp_path / "o"))
    assert "not a LeRobot dataset" in error("--input", str(tmp_path), "--output", str(tmp_path / "o"))
    assert "exists; pass --overwrite" in error("--input", str(raw), "--output", str(prepared))
    (tmp_path / "file").write_text("x")
    assert "is a file" in error("--input", str(raw), "--output", str(tmp_path / "file"))
    one = tmp_path / "one"
    write_raw_dataset(one, towns={"town_a": 2, "town_b": 1}, frames=4)
    assert "split town town_b has 1 episode(s)" in error("--input", str(one), "--output", str(tmp_path / "o"))
    bare = tmp_path / "bare"
    write_raw_dataset(bare, towns={"town_b": 2}, frames=2, caril=False)
    assert "meta/caril.json not found" in error(
        "--input", str(bare), "--output", str(tmp_path / "o"), "--train-towns", ""
    )
    assert "already a prepared split" in error("--input", str(prepared / "train"), "--output", str(tmp_path / "o"))


def test_overwrite_replaces_a_prepared_output(raw, tmp_path):
    out = tmp_path / "twice"
    assert prepare.main(["--input", str(raw), "--output", str(out), "--flip", "none"]) == 0
    assert prepare.main(["--input", str(raw), "--output", str(out), "--overwrite", "--flip", "all"]) == 0
    test = read_table(out / "test", [SOURCE_FLIPPED_KEY]).to_pydict()
    assert any(test[SOURCE_FLIPPED_KEY])  # --flip all mirrors the test split too
