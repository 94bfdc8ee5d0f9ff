"""caril-collect for real: tiny collections in the driving env, loaded back with LeRobot."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets import LeRobotDataset

from caril_policy.data.collect import cli as collect
from caril_policy.data.collect.recording import TEST_INTERRUPT_ENV
from caril_policy.data.collect.shards import staging_dir_for
from caril_policy.data.hub.cards import render_dataset_card
from caril_policy.data.metadata import (
    ACTION_KEY,
    EXECUTED_ACTION_KEY,
    EXPERT_STEERING_KEY,
    LANE_KEY,
    POSE_KEY,
    PROGRESS_KEY,
    parse_task,
    read_caril_metadata,
)
from caril_policy.data.prepare import cli as prepare
from caril_policy.executor import TEST_KILL_ENV
from caril_policy.sim import CarilDrivingEnv, World, draw_scenario
from caril_policy.sim.roads import town_route
from tests.test_data_support import decode_png, read_table

IMAGE = "observation.images.front"
BASE = [
    "--towns", "town_a,town_b",
    "--routes", "straight,one_turn",
    "--episodes", "2",
    "--max-steps", "12",
    "--image-size", "32",
    "--pilot-episodes", "1",
    "--seed", "7",
    "--repo-id", "local/tiny",
]  # fmt: skip
EPISODES = 2 * 2 * 2


def run(out: Path, *extra: str, workers: int = 2) -> int:
    return collect.main(["--output", str(out), *BASE, "--workers", str(workers), *extra])


def table(root: Path):
    return read_table(root).drop_columns([]).to_pydict()


@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("collect") / "tiny"
    assert run(out) == 0
    return out


SCENARIO_ARGS = ["--scenarios", "train", "--episodes", "3", "--max-steps", "12", "--image-size", "32", "--seed", "7"]


@pytest.fixture(scope="module")
def scenario_collection(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("collect") / "roads"
    assert collect.main(["--output", str(out), *SCENARIO_ARGS, "--pilot-episodes", "1", "--workers", "1"]) == 0
    return out


def episode_road(caril: dict, episode: dict):
    """The road an episode was recorded on, rebuilt from the dataset's own record."""
    if caril["collection"]["scenarios"]:
        return draw_scenario(episode["town"], episode["scenario_index"], caril["collection"]["seed"], "record").route
    return town_route(episode["town"], episode["route"])


def test_dataset_loads_with_lerobot(collected):
    ds = LeRobotDataset("local/tiny", root=collected)
    meta = ds.meta
    assert meta.fps == 10
    assert meta.total_episodes == EPISODES
    features = meta.features
    assert features[IMAGE]["dtype"] == "image"
    assert tuple(features[IMAGE]["shape"]) == (32, 32, 3)
    assert features[IMAGE]["names"] == ["height", "width", "channels"]
    action = dict(features[ACTION_KEY])
    record = action.pop("info")["caril"]  # the copy of the CARIL record LeRobot's dataset tools keep
    assert action == {"dtype": "float32", "shape": (1,), "names": ["steering"]}
    caril = read_caril_metadata(collected)
    assert record == {key: caril[key] for key in ("steering_scale", "steering_range_rad", "world")}
    for key in (EXECUTED_ACTION_KEY, POSE_KEY, LANE_KEY, PROGRESS_KEY, EXPERT_STEERING_KEY):
        assert features[key]["dtype"] == "float32"
    # the policy sees only the image
    assert [k for k in features if k.startswith("observation.")] == [IMAGE]
    assert [k for k in features if k.startswith("action")] == [ACTION_KEY]
    assert not (collected / "videos").exists()
    tasks = {parse_task(t) for t in meta.tasks.index}
    assert tasks == {(town, route) for town in ("town_a", "town_b") for route in ("straight", "one_turn")}
    item = ds[0]
    assert item[IMAGE].shape == (3, 32, 32) and item[ACTION_KEY].numel() == 1
    assert not staging_dir_for(collected).exists()


def test_caril_json(collected):
    caril = read_caril_metadata(collected)
    frames = LeRobotDataset("local/tiny", root=collected).meta.total_frames
    assert caril["frames"] == frames and caril["episodes"] == EPISODES
    assert isinstance(caril["steering_scale"], float) and isinstance(caril["steering_range_rad"], float)
    assert caril["steering_range_deg"] == pytest.approx(math.degrees(caril["steering_range_rad"]))
    assert caril["steering_range_deg"] % 5 == 0 and 5 <= caril["steering_range_deg"] <= 60
    choice = caril["steering_range_choice"]
    assert choice["mode"] == "auto" and choice["max_saturated"] == 0.01
    pilots = choice["pilots"]  # scanned upwards from 5 deg; the first one within the limit is chosen
    assert [p["steering_range_deg"] for p in pilots] == [5.0 * k for k in range(1, len(pilots) + 1)]
    assert pilots[-1]["steering_range_deg"] == caril["steering_range_deg"]
    assert all(p["saturated_share"] > 0.01 for p in pilots[:-1])
    assert pilots[-1]["saturated_share"] <= 0.01 or caril["steering_range_deg"] == choice["cap_deg"]
    assert sum(caril["class_histogram"]) == frames and len(caril["class_histogram"]) == 11
    assert set(caril["saturated_share"]) >= {"chosen_scale", "paper_scale_4"}
    assert caril["saturated_share"]["chosen_scale"] <= 0.02
    assert {"q01", "q50", "q99", "abs_q90"} <= set(caril["label_quantiles"])
    config = caril["collection"]
    assert config["towns"] == ["town_a", "town_b"] and config["routes"] == ["straight", "one_turn"]
    assert config["episodes_per_route"] == 2 and config["seed"] == 7 and config["image_size"] == [32, 32]
    assert config["noise"] == {"process": "ornstein-uhlenbeck", "theta": 0.15, "sigma": 0.15, "dt": 0.1}
    assert {"camera", "palette", "speed", "fps", "initial_offset_m", "initial_heading_deg"} <= set(config)
    seeds = [e["seed"] for e in caril["episodes_table"]]
    assert len(set(seeds)) == EPISODES
    assert [e["episode_index"] for e in caril["episodes_table"]] == list(range(EPISODES))


@pytest.mark.parametrize("dataset", ["collected", "scenario_collection"])
def test_action_is_the_expert_label_at_the_visited_state(dataset, request):
    """Replay each episode in the world recorded in meta/caril.json with its recorded executed actions:
    the env's expert_action at every visited state is the recorded `action`, and the observation is the
    recorded image."""
    collected = request.getfixturevalue(dataset)
    caril = read_caril_metadata(collected)
    rows = read_table(collected).to_pylist()
    differs = 0
    for episode in caril["episodes_table"]:
        frames = [r for r in rows if r["episode_index"] == episode["episode_index"]]
        assert [r["frame_index"] for r in frames] == list(range(episode["frames"]))
        env = CarilDrivingEnv(route=episode_road(caril, episode), world=World.from_dict(caril["world"]))
        obs, info = env.reset(seed=episode["seed"])
        for row in frames:
            assert row[ACTION_KEY] == np.float32(info["expert_action"])
            assert row[EXPERT_STEERING_KEY] == np.float32(info["expert_steering"])
            assert row[LANE_KEY] == pytest.approx([info["lateral_offset"], info["heading_error"]], abs=1e-5)
            assert np.array_equal(decode_png(row[IMAGE]["bytes"]), obs["pixels"]["front"])
            differs += row[EXECUTED_ACTION_KEY] != row[ACTION_KEY]
            obs, _, _, _, info = env.step(np.array([row[EXECUTED_ACTION_KEY]], dtype=np.float32))
            assert info["applied_action"] == pytest.approx(row[EXECUTED_ACTION_KEY])
    assert differs > 0.9 * len(rows)  # noise > 0: executed != label


def test_scenario_collection_records_one_random_road_per_episode(scenario_collection):
    caril = read_caril_metadata(scenario_collection)
    episodes = caril["episodes_table"]
    assert caril["scenarios"] == "train" and [e["scenario_index"] for e in episodes] == [0, 1, 2]
    roads = [episode_road(caril, e) for e in episodes]
    assert len({road.segments for road in roads}) == 3 and all(road.town == "train" for road in roads)
    dataset = LeRobotDataset("local/roads", root=scenario_collection)
    tasks = {parse_task(task) for task in dataset.meta.tasks.index}
    assert tasks == {("train", road.name) for road in roads}
    assert World.from_dict(caril["world"]).image_size == (32, 32)


def test_same_seed_same_data_whatever_the_workers(collected, tmp_path):
    out = tmp_path / "one_worker"
    assert run(out, workers=1) == 0
    assert table(out) == table(collected)
    a, b = read_caril_metadata(out), read_caril_metadata(collected)
    for key in ("steering_scale", "steering_range_rad", "class_histogram", "episodes_table", "label_quantiles"):
        assert a[key] == b[key]


def test_no_noise_executes_the_expert(tmp_path):
    out = tmp_path / "clean"
    assert (
        run(out, "--noise-sigma", "0", "--steering-range", "30", "--episodes", "1", "--towns", "town_a", workers=1) == 0
    )
    data = read_table(out, [ACTION_KEY, EXECUTED_ACTION_KEY]).to_pydict()
    assert data[ACTION_KEY] == data[EXECUTED_ACTION_KEY]
    assert read_caril_metadata(out)["steering_range_deg"] == 30


def test_hard_kill_keeps_finished_episodes_and_resume_completes(collected, tmp_path):
    out = tmp_path / "killed"
    env = {**os.environ, TEST_INTERRUPT_ENV: "KILL:3"}
    command = [sys.executable, "-m", "caril_policy.data.collect.cli", "--output", str(out), *BASE, "--workers", "2"]
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == -9, result.stderr[-2000:]
    staging = staging_dir_for(out)
    assert not out.exists() and (staging / "plan.json").is_file()
    shards = sorted((staging / "shards").iterdir())
    assert 3 <= len(shards) < EPISODES
    for shard in shards:  # every finished episode is a loadable LeRobotDataset
        ds = LeRobotDataset("local/shard", root=shard)
        assert ds.meta.total_episodes == 1 and len(ds) == ds.meta.total_frames > 0
    assert run(out, "--resume") == 0
    assert table(out) == table(collected)
    assert not staging.exists()


def test_a_killed_worker_ends_in_one_sentence_and_resume_completes(collected, tmp_path):
    out, staging = tmp_path / "killed", staging_dir_for(tmp_path / "killed")
    env = {**os.environ, TEST_KILL_ENV: f"3:1:{tmp_path / 'tries'}"}  # the worker that starts episode 3 dies
    script = "import sys; from caril_policy.cli_support import caril_collect; sys.exit(caril_collect())"
    command = [sys.executable, "-c", script, "--output", str(out), *BASE, "--workers", "2"]
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr[-2000:]
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("caril-collect: a recording worker process died (killed, or out of memory; fewer --workers")
    assert f"finished episodes stay in {staging}: rerun the same command with --resume to finish" in last
    shards = sorted(path.name for path in (staging / "shards").iterdir())
    assert "episode-000003" not in shards and 1 <= len(shards) < EPISODES
    assert run(out, "--resume") == 0
    assert table(out) == table(collected)
    assert not staging.exists()


@pytest.fixture
def ctrl_c_raises():
    """Ctrl-C raises KeyboardInterrupt, as in a terminal, even where this run inherited SIGINT ignored
    (a background job without job control does)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_ctrl_c_then_resume(collected, tmp_path, monkeypatch, capsys, ctrl_c_raises):
    out = tmp_path / "interrupted"
    monkeypatch.setenv(TEST_INTERRUPT_ENV, "INT:2")
    assert run(out) == 130
    monkeypatch.delenv(TEST_INTERRUPT_ENV)
    assert "rerun the same command with --resume" in capsys.readouterr().err
    staging = staging_dir_for(out)
    assert len(list((staging / "shards").iterdir())) >= 2 and not out.exists()
    with pytest.raises(SystemExit):
        run(out)  # no silent restart over an interrupted run
    assert "pass --resume to continue it" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        run(out, "--resume", "--noise-sigma", "0.2")
    assert "used other settings (noise.sigma: was 0.15, now 0.2)" in capsys.readouterr().err
    assert run(out, "--resume", workers=1) == 0  # the number of workers may change
    assert table(out) == table(collected)
    with pytest.raises(SystemExit):
        run(out, "--resume")
    assert "already complete" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--towns", "town_a,town_q"], "unknown town(s) town_q"),
        (["--routes", "loop"], "unknown route(s) loop"),
        (["--episodes", "0"], "--episodes must be positive"),
        (["--image-size", "0"], "--image-size must be positive"),
        (["--image-size", "big"], "--image-size must be N or HxW"),
        (["--image-size", "8"], "--image-size sides must be from 16"),
        (["--steering-range", "-5"], "--steering-range must be in (0, 90]"),
        (["--noise-sigma", "-1"], "--noise-sigma must be a non-negative number"),
        (["--workers", "0"], "--workers must be positive"),
        (["--resume"], "--resume: no interrupted collection at"),
        (["--resume", "--overwrite"], "--resume and --overwrite exclude each other"),
    ],
)
def test_bad_input_fails_before_any_work(tmp_path, capsys, extra, message):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_info:
        run(out, *extra)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists() and not staging_dir_for(out).exists()


def test_output_checks(collected, tmp_path, capsys):
    file = tmp_path / "file"
    file.write_text("not a dataset")
    with pytest.raises(SystemExit):
        run(file)
    assert "is a file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        run(collected)
    assert "exists; pass --overwrite to replace it" in capsys.readouterr().err
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(SystemExit):
        run(other, "--overwrite")
    assert "is not a LeRobot dataset; refusing to replace it" in capsys.readouterr().err
    assert (other / "notes.txt").read_text() == "keep me"


def test_prepare_and_card_on_a_collection(collected, tmp_path):
    out = tmp_path / "prepared"
    assert prepare.main(["--input", str(collected), "--output", str(out), "--test-fraction", "0.5"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    caril = read_caril_metadata(collected)
    for split in ("train", "test"):
        prepared = read_caril_metadata(out / split)
        assert prepared["steering_scale"] == caril["steering_scale"]
        assert prepared["steering_range_rad"] == caril["steering_range_rad"]
        assert summary["splits"][split]["frames"] == LeRobotDataset("x", root=out / split).meta.total_frames
    card = str(render_dataset_card(collected, "user/caril-tiny"))
    assert f"| Frames | {caril['frames']} |" in card
    assert "| frames | " + " | ".join(str(c) for c in caril["class_histogram"]) + " |" in card


def test_video_storage_records_the_same_episodes_as_mp4_and_prepares(collected, tmp_path):
    out = tmp_path / "video"
    assert run(out, "--storage", "video", workers=1) == 0
    video, png = LeRobotDataset("local/tiny", root=out), LeRobotDataset("local/tiny", root=collected)
    assert video.meta.features[IMAGE]["dtype"] == "video" and any((out / "videos").rglob("*.mp4"))
    assert table(out) == {k: v for k, v in table(collected).items() if k != IMAGE}  # same labels, no PNG column
    for i in (0, len(png) - 1):  # lossy, close to the PNG frame
        assert (video[i][IMAGE] - png[i][IMAGE]).abs().mean() < 0.05
    assert "MP4 video" in str(render_dataset_card(out, "user/caril-tiny-video"))
    prepared = tmp_path / "prepared"
    assert prepare.main(["--input", str(out), "--output", str(prepared), "--test-fraction", "0.5"]) == 0
    train = LeRobotDataset("x", root=prepared / "train")
    assert train.meta.features[IMAGE]["dtype"] == "video"
    flipped = [i for i in range(len(train)) if train[i]["source.flipped"]]
    assert flipped and len(train) == 2 * len(flipped)
