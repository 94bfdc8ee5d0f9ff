"""The EarthRover SDK served by the driving world: LeRobot's unmodified ``earthrover_mini_plus`` robot, the
``caril_expert`` teleoperator and the real ``lerobot-record`` against ``caril-rover-sim``'s server (loopback
only; every server is started and stopped by its test; every loop bounded)."""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import requests
from lerobot.datasets import LeRobotDataset
from lerobot.robots.earthrover_mini_plus import EarthRoverMiniPlus, EarthRoverMiniPlusConfig
from lerobot.utils.constants import ACTION, OBS_STR
from lerobot.utils.errors import DeviceNotConnectedError
from lerobot.utils.feature_utils import hw_to_dataset_features

from caril_policy.rover import cli, kinematics
from caril_policy.rover.caril_expert import CarilExpert
from caril_policy.rover.config_caril_expert import CarilExpertConfig
from caril_policy.rover.rover_world import Roads, RoverWorld
from caril_policy.rover.score import read_log, score_episodes, summarize
from caril_policy.rover.server import RoverServer
from caril_policy.sim.world import World

ROVER_PORT = 8000  # LeRobot's unmodified robot talks to http://localhost:8000 only
BIN = Path(sys.executable).parent
SMALL = World(image_size=(96, 128))  # the robot resizes every frame to 480x640 anyway
ROADS = Roads()


@contextlib.contextmanager
def rover_server(log_path: Path, world: World = SMALL, roads: Roads = ROADS, port: int = ROVER_PORT):
    """A RoverServer on 127.0.0.1:``port`` in a thread, logging to ``log_path``; stopped on exit."""
    try:
        server = RoverServer(None, "127.0.0.1", port)
    except OSError as error:
        if error.errno == errno.EADDRINUSE:
            pytest.fail(
                f"port {port} on 127.0.0.1 is taken: LeRobot's unmodified earthrover_mini_plus robot talks only to "
                f"localhost:{port}, so these tests need it; stop what listens there (a caril-rover-sim?) and rerun"
            )
        raise
    with log_path.open("w") as log, server:
        server.world = RoverWorld(world, roads, log)
        thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        thread.start()
        try:
            yield server
        finally:
            server.shutdown()
            thread.join(timeout=10)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def robot(tmp_path: Path, **config) -> EarthRoverMiniPlus:
    return EarthRoverMiniPlus(EarthRoverMiniPlusConfig(calibration_dir=tmp_path / "calibration", **config))


def state(port: int = ROVER_PORT) -> dict:
    return requests.get(f"http://127.0.0.1:{port}/caril/state", timeout=5).json()


def test_the_unmodified_robot_reads_moving_frames_and_telemetry_and_its_actions_move_the_car(tmp_path):
    with rover_server(tmp_path / "log.jsonl"):
        rover = robot(tmp_path)
        assert rover.sdk_base_url == "http://localhost:8000"
        rover.connect()
        previous = rover.get_observation()
        assert previous["front"].shape == previous["rear"].shape == (480, 640, 3)
        assert previous["front"].std() > 5 and previous["rear"].std() > 5  # pictures, not the robot's zeros
        start = state()
        for step in range(1, 9):
            rover.send_action({"linear_velocity": 1.0, "angular_velocity": 0.0})
            observation = rover.get_observation()
            # a dead server would repeat the last frame: every step must show a new one, front and rear
            assert not np.array_equal(observation["front"], previous["front"]), step
            assert not np.array_equal(observation["rear"], previous["rear"]), step
            assert observation["gps_latitude"] != previous["gps_latitude"] or (
                observation["gps_longitude"] != previous["gps_longitude"]
            )
            assert observation["speed"] == pytest.approx(SMALL.speed)
            previous = observation
        moved = state()
        assert moved["steps"] == start["steps"] + 8
        assert moved["progress"] - start["progress"] == pytest.approx(8 * SMALL.speed / SMALL.policy_frequency, 0.05)

        # angular > 0 turns left (counter-clockwise): the compass orientation falls; < 0 turns right
        for angular, sign in ((1.0, -1), (-1.0, 1)):
            before = rover.get_observation()["orientation"]
            rover.send_action({"linear_velocity": 1.0, "angular_velocity": angular})
            turned = rover.get_observation()["orientation"]
            change = (turned - before + 180) % 360 - 180
            assert sign * change > 1.0, (angular, change)
            assert rover.get_observation()["gyroscope_z"] * sign < 0  # yaw rate, counter-clockwise positive

        standing = state()
        rover.send_action({"linear_velocity": 0.0, "angular_velocity": 0.5})
        stopped = state()
        assert (stopped["x"], stopped["y"]) == (standing["x"], standing["y"])
        assert stopped["steps"] == standing["steps"] + 1
        rover.disconnect()  # sends a stop: one more step
        assert state()["steps"] == stopped["steps"] + 1


@pytest.mark.parametrize(
    "body",
    [
        b"not json",
        b"[]",
        b'{"command": 3}',
        b'{"linear": 1, "angular": 0}',
        b'{"command": {"linear": "fast", "angular": 0}}',
        b'{"command": {"linear": 1}}',
        b'{"command": {"linear": NaN, "angular": 0}}',
        b'{"command": {"linear": true, "angular": 0}}',
        b'{"command": {"linear": 1, "angular": 0, "lamp": 7}}',
    ],
)
def test_a_malformed_control_body_gets_a_400_and_the_server_keeps_serving(tmp_path, body):
    with rover_server(tmp_path / "log.jsonl"):
        url = f"http://127.0.0.1:{ROVER_PORT}"
        refused = requests.post(f"{url}/control", data=body, timeout=5)
        assert refused.status_code == 400 and refused.json()["error"]
        assert state()["steps"] == 0  # nothing moved
        assert requests.get(f"{url}/control", timeout=5).status_code == 405
        assert requests.get(f"{url}/nowhere", timeout=5).status_code == 404
        good = requests.post(f"{url}/control", json={"command": {"linear": 1, "angular": 0, "lamp": 1}}, timeout=5)
        assert good.status_code == 200 and state()["steps"] == 1
        assert requests.get(f"{url}/data", timeout=5).json()["lamp"] == 1
        assert requests.get(f"{url}/v2/front", timeout=5).json()["front_frame"]


def test_the_expert_teleoperator_keeps_the_car_on_its_lane_and_fails_loudly_without_a_server(tmp_path):
    roads = Roads(towns=("town_a",), routes=("one_turn",))
    with rover_server(tmp_path / "log.jsonl", World(image_size=(32, 32)), roads):
        rover, expert = robot(tmp_path), CarilExpert(CarilExpertConfig(calibration_dir=tmp_path / "teleop"))
        expert.connect()
        rover.connect()
        assert set(expert.action_features) == set(rover.action_features)
        for _ in range(120):
            rover.get_observation()
            rover.send_action(expert.get_action())
        rover.disconnect()
    scores = score_episodes(read_log(tmp_path / "log.jsonl"))
    assert scores[0].outcome in ("goal", "unfinished") and all(s.outcome != "departure" for s in scores)
    assert scores[0].max_abs_lateral_offset < 0.5 and scores[0].progress_fraction > 0.3
    with pytest.raises(DeviceNotConnectedError, match="caril-rover-sim"):
        CarilExpert(CarilExpertConfig(sdk_url=f"http://127.0.0.1:{free_port()}", timeout_s=1)).connect()


def test_the_expert_slows_for_curves_and_its_angular_command_is_the_kinematics_inverse():
    world = World(speed=8.0)
    for steering in (-0.4, -0.1, 0.0, 0.2, world.steering_range):
        angular = kinematics.angular_for(steering, world.speed, world)
        assert kinematics.steering_for(1.0, angular, world) == pytest.approx(steering, abs=1e-9)
    assert kinematics.steering_for(1.0, 1.0, world) == pytest.approx(-world.steering_range)  # left is negative
    # at half speed the full command asks for more than the full steering angle gives: clipped
    assert kinematics.steering_for(0.5, -1.0, world) == pytest.approx(world.steering_range)
    assert kinematics.steering_for(0.0, 1.0, world) == 0.0 and kinematics.speed_for(-1.0, world) == 0.0
    rover = RoverWorld(World(image_size=(16, 16)), Roads(scenarios="held_out"))  # 14-19 m curves
    linears = []
    for _ in range(150):
        command = rover.expert()
        linears.append(command["linear_velocity"])
        rover.control(command["linear_velocity"], command["angular_velocity"])
    # full speed on the straight; sqrt(2 m/s^2 * 19 m) = 6.2 m/s at most in the turn
    assert max(linears) == 1.0 and min(linears) < 6.2 / 8.0


def test_score_counts_departures_and_completions_from_the_log(tmp_path, capsys):
    log = tmp_path / "log.jsonl"
    with log.open("w") as stream:
        rover = RoverWorld(World(image_size=(16, 16)), Roads(towns=("town_a",), routes=("straight",)), stream)
        for _ in range(100):  # hard left: off the lane
            if rover.control(1.0, 1.0)["off_road"]:
                break
        for _ in range(400):  # the expert drives the next episode to the goal
            command = rover.expert()
            if rover.control(command["linear_velocity"], command["angular_velocity"])["progress_fraction"] >= 1:
                break
        rover.control(1.0, 0.0)  # the third episode: one step, unfinished
    assert cli.main(["score", str(log), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["outcomes"] == {"goal": 1, "departure": 1, "time_limit": 0, "unfinished": 1}
    assert summary["departure_rate"] == pytest.approx(1 / 3) and summary["completion_rate"] == pytest.approx(1 / 3)
    assert cli.main(["score", str(log)]) == 0
    assert "1 departures (33%), 1 completed (33%)" in capsys.readouterr().out
    assert summarize(score_episodes(read_log(log)))["steps"] == summary["steps"]


def test_the_server_command_refuses_a_port_in_use_and_an_existing_log_before_touching_it(tmp_path, capsys):
    log = tmp_path / "log.jsonl"
    log.write_text('{"event": "start"}\n')
    with pytest.raises(SystemExit) as refused:
        cli.main(["--log", str(log), "--port", str(free_port())])
    assert refused.value.code == 2 and "--log" in capsys.readouterr().err
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert cli.main(["--log", str(log), "--overwrite", "--port", str(port)]) == 1
    assert f"port {port} on 127.0.0.1 is in use" in capsys.readouterr().err
    assert log.read_text() == '{"event": "start"}\n'  # another server's log is never truncated
    with pytest.raises(SystemExit):
        cli.main(["--log", str(tmp_path / "new.jsonl"), "--fps", "0"])
    assert "--fps" in capsys.readouterr().err


def test_the_plugin_makes_the_robot_honour_sdk_url(tmp_path):
    import lerobot_policy_caril  # noqa: F401  (what LeRobot's tools import: installs the patch)

    port = free_port()
    with rover_server(tmp_path / "log.jsonl", port=port):
        rover = robot(tmp_path, sdk_url=f"http://127.0.0.1:{port}")
        assert rover.sdk_base_url == f"http://127.0.0.1:{port}"
        rover.connect()
        rover.send_action({"linear_velocity": 1.0, "angular_velocity": 0.0})
        assert rover.get_observation()["speed"] == pytest.approx(SMALL.speed)
        assert state(port)["steps"] == 1
        rover.disconnect()


def run_lerobot(command: str, *args: str) -> subprocess.CompletedProcess:
    """Run LeRobot's console script ``command`` (no TTY, one torch thread); it must succeed."""
    result = subprocess.run(
        [str(BIN / command), *args],
        capture_output=True,
        text=True,
        timeout=400,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        stdin=subprocess.DEVNULL,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return result


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> tuple[Path, Path, int]:
    """``lerobot-record`` with the expert teleoperator: 2 episodes of 1 s; (dataset root, server log, steps)."""
    tmp = tmp_path_factory.mktemp("recorded")
    with rover_server(tmp / "log.jsonl"):
        run_lerobot(
            "lerobot-record",
            "--robot.type=earthrover_mini_plus",
            f"--robot.calibration_dir={tmp / 'calibration'}",
            "--teleop.type=caril_expert",
            f"--teleop.calibration_dir={tmp / 'teleop'}",
            "--dataset.repo_id=local/rover_recorded",
            f"--dataset.root={tmp / 'dataset'}",
            "--dataset.num_episodes=2",
            "--dataset.episode_time_s=1",
            "--dataset.reset_time_s=0",
            "--dataset.fps=10",
            "--dataset.single_task=follow the road",
            "--dataset.video=false",
            "--dataset.push_to_hub=false",
            "--play_sounds=false",
        )
        steps = state()["steps"]
    return tmp / "dataset", tmp / "log.jsonl", steps


def test_lerobot_record_with_the_expert_teleoperator_writes_a_dataset_of_the_robots_format(tmp_path, recorded):
    root, log_path, steps = recorded
    dataset = LeRobotDataset("local/rover_recorded", root=root)
    probe = robot(tmp_path)
    expected = hw_to_dataset_features(probe.action_features, ACTION, use_video=False)
    expected |= hw_to_dataset_features(probe.observation_features, OBS_STR, use_video=False)
    for key, feature in expected.items():
        assert dataset.features[key]["dtype"] == feature["dtype"], key
        assert tuple(dataset.features[key]["shape"]) == tuple(feature["shape"]), key
        assert dataset.features[key]["names"] == feature["names"], key
    assert dataset.meta.robot_type == "earthrover_mini_plus" and dataset.num_episodes == 2
    assert 2 <= dataset.num_frames <= steps  # every frame is one world step (the loop may run below 10 Hz)
    actions = np.stack([dataset[i][ACTION].numpy() for i in range(dataset.num_frames)])
    assert np.all(np.abs(actions) <= 1) and np.all(actions[:, 0] > 0)  # the expert drives forward
    first, last = dataset[0]["observation.images.front"], dataset[dataset.num_frames - 1]["observation.images.front"]
    assert not np.array_equal(first.numpy(), last.numpy())
    log = read_log(log_path)
    assert sum(r["event"] == "step" for r in log) == steps and math.isfinite(log[-1]["x"])


@pytest.fixture(scope="module")
def rover_checkpoint(recorded, tmp_path_factory) -> Path:
    """A CARIL checkpoint from ``lerobot-train`` (1 step) on the recorded rover dataset: two 480x640 cameras, the
    telemetry state and the 2-D action, steering = angular_velocity."""
    output = tmp_path_factory.mktemp("train") / "run"
    run_lerobot(
        "lerobot-train",
        "--dataset.repo_id=local/rover_recorded",
        f"--dataset.root={recorded[0]}",
        "--dataset.use_imagenet_stats=false",
        "--policy.type=caril",
        "--policy.backbone=resnet18",
        "--policy.pretrained_backbone_weights=null",
        "--policy.steering_action=angular_velocity",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--steps=1",
        "--batch_size=2",
        "--num_workers=0",
        f"--output_dir={output}",
    )
    return output / "checkpoints" / "last" / "pretrained_model"


@pytest.mark.parametrize("strategy", ["base", "sentry"])
def test_lerobot_rollout_drives_the_simulated_rover_with_a_caril_checkpoint(tmp_path, rover_checkpoint, strategy):
    recording = tmp_path / "rollout_rover"
    dataset_flags = [
        "--dataset.repo_id=local/rollout_rover",
        f"--dataset.root={recording}",
        "--dataset.single_task=follow the road",
        "--dataset.video=false",
        "--dataset.push_to_hub=false",
    ]
    with rover_server(tmp_path / "log.jsonl"):
        run_lerobot(
            "lerobot-rollout",
            "--robot.type=earthrover_mini_plus",
            f"--robot.calibration_dir={tmp_path / 'calibration'}",
            f"--policy.path={rover_checkpoint}",
            f"--strategy.type={strategy}",
            "--duration=3",
            "--fps=10",
            "--play_sounds=false",
            *(dataset_flags if strategy == "sentry" else ["--task=follow the road"]),
        )
    log = read_log(tmp_path / "log.jsonl")
    commands = [(r["linear"], r["angular"]) for r in log if r["event"] == "step"]
    assert commands[-1] == (0.0, 0.0)  # the robot's stop at disconnect
    driven = commands[:-1]
    assert len(driven) >= 2 and all(linear != 0.0 or angular != 0.0 for linear, angular in driven)
    summary = summarize(score_episodes(log))
    assert summary["steps"] == len(commands) and summary["episodes"] >= 1
    if strategy == "sentry":  # records while driving, in the robot's format
        dataset = LeRobotDataset("local/rollout_rover", root=recording)
        assert dataset.num_frames >= 1 and dataset.features[ACTION]["names"] == ["linear_velocity", "angular_velocity"]
