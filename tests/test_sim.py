"""The driving world: the real env, its cameras, expert and disturbance (no mocks)."""

import json
import math
import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from caril_policy.sim import (
    ENV_ID,
    PALETTES,
    ROUTE_NAMES,
    TOWNS,
    CarilDrivingEnv,
    OrnsteinUhlenbeckNoise,
    build_route,
    expert_steering,
)

SMALL = (32, 32)


def run_expert(env: CarilDrivingEnv, seed: int = 0):
    """Drive the episode with the expert's label; return the reset info and every step's info."""
    _, info = env.reset(seed=seed)
    first, infos = info, []
    while True:
        _, _, terminated, truncated, info = env.step(np.array([info["expert_action"]], np.float32))
        infos.append(info)
        if terminated or truncated:
            return first, infos


def color_share(frame: np.ndarray, color, tolerance: int = 12) -> float:
    """Share of pixels within ``tolerance`` of ``color`` on every channel."""
    return float(np.mean(np.all(np.abs(frame.astype(int) - color) <= tolerance, axis=-1)))


def road_balance(frame: np.ndarray, road_color) -> float:
    """Share of road pixels in the right half minus the share in the left half."""
    road = np.all(np.abs(frame.astype(int) - road_color) <= 12, axis=-1)
    half = frame.shape[1] // 2
    return float(road[:, half:].mean() - road[:, :half].mean())


def marking_columns(frame: np.ndarray, row: int) -> np.ndarray:
    """Columns of lane-marking pixels (bright on all channels) in ``row``."""
    return np.flatnonzero(frame[row].min(axis=-1) > 140)


def test_check_env_passes_without_warnings():
    env = gym.make(ENV_ID, route="one_turn", image_size=SMALL, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    assert env.unwrapped.metadata["render_fps"] == 10


@pytest.mark.parametrize("camera", ["front", "bev"])
@pytest.mark.parametrize("size", [(48, 80), (160, 160)])
def test_observation_matches_space(camera, size):
    env = CarilDrivingEnv(camera=camera, image_size=size)
    obs, _ = env.reset(seed=0)
    frame = obs["pixels"][camera]
    assert list(obs) == ["pixels"] and list(obs["pixels"]) == [camera]
    assert frame.shape == (*size, 3) and frame.dtype == np.uint8
    assert env.observation_space["pixels"][camera].shape == (*size, 3)
    assert obs in env.observation_space
    obs, *_ = env.step(np.array([0.0], np.float32))
    assert obs in env.observation_space


@pytest.mark.parametrize("palette", list(PALETTES))
@pytest.mark.parametrize("camera", ["front", "bev"])
def test_frames_show_road_and_markings_and_change_through_a_turn(camera, palette):
    env = CarilDrivingEnv(
        town="town_a", route="one_turn", camera=camera, palette=palette, initial_offset=0.0, image_size=(160, 160)
    )
    obs, info = env.reset(seed=0)
    frames = {"start": obs["pixels"][camera]}
    colors = PALETTES[palette]
    while "turn" not in frames:
        obs, _, terminated, _, info = env.step(np.array([info["expert_action"]], np.float32))
        assert not terminated
        if info["progress"] > 70.0:  # inside the 90 deg right turn (50 m to 97 m)
            frames["turn"] = obs["pixels"][camera]
    for frame in frames.values():
        assert frame.std() > 10
        assert color_share(frame, colors.road) > 0.15
        assert color_share(frame, colors.grass) > 0.02
        assert color_share(frame, colors.marking, tolerance=40) > 0.002
    if camera == "front":
        assert color_share(frames["start"][:10], colors.sky_top, tolerance=30) > 0.5
    # the road ahead bends right: more of it in the right half of the view's far part
    far = slice(64, 90) if camera == "front" else slice(0, 64)
    balance = {key: road_balance(frame[far], colors.road) for key, frame in frames.items()}
    assert balance["turn"] > balance["start"] + 0.1


def test_cameras_are_not_mirrored():
    """A car right of its lane centre sees the solid right edge line closer to the image centre."""
    columns = {}
    for camera, row in (("front", 100), ("bev", 100)):
        env = CarilDrivingEnv(route="straight", camera=camera, initial_offset=0.75, image_size=(160, 160))
        for seed in range(50):
            obs, info = env.reset(seed=seed)
            side = "right" if info["lateral_offset"] > 0.4 else "left" if info["lateral_offset"] < -0.4 else None
            if side and (camera, side) not in columns:
                right_half = marking_columns(obs["pixels"][camera], row)
                columns[camera, side] = right_half[right_half > 80].min()
    assert columns["front", "right"] < columns["front", "left"]
    assert columns["bev", "right"] < columns["bev", "left"]


def test_frames_render_under_the_dummy_sdl_driver():
    script = """
import json
import pygame
pygame.display.init()  # what highway-env's viewer would do; the env draws without pygame
import numpy as np
from caril_policy.sim import CarilDrivingEnv
stats = {}
for camera in ("front", "bev"):
    env = CarilDrivingEnv(camera=camera, image_size=(64, 64), render_mode="rgb_array")
    obs, info = env.reset(seed=0)
    for _ in range(3):
        obs, *_ = env.step(np.array([0.0], np.float32))
    stats[camera] = [float(obs["pixels"][camera].std()), float(env.render().std())]
print(json.dumps({"driver": pygame.display.get_driver(), "stats": stats}))
"""
    environment = {**os.environ, "SDL_VIDEODRIVER": "dummy", "PYGAME_HIDE_SUPPORT_PROMPT": "1"}
    result = subprocess.run(
        [sys.executable, "-c", script], env=environment, capture_output=True, text=True, timeout=120, check=True
    )
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["driver"] == "dummy"
    for observation_std, render_std in report["stats"].values():
        assert observation_std > 10 and render_std > 10


@pytest.mark.parametrize("route", ROUTE_NAMES)
@pytest.mark.parametrize("town", list(TOWNS))
def test_noise_free_expert_completes_every_route(town, route):
    env = CarilDrivingEnv(town=town, route=route, image_size=(16, 16), initial_offset=0.0)
    _, infos = run_expert(env)
    final = infos[-1]
    assert final["goal_reached"] and final["is_success"] and not final["off_road"]
    assert max(abs(info["lateral_offset"]) for info in infos) < 0.5
    assert 150 <= len(infos) <= 400
    assert env.route_length <= final["progress"] < env.route_length + env.speed / env.policy_frequency


def test_reward_sums_to_route_progress():
    env = CarilDrivingEnv(route="one_turn", image_size=SMALL)
    env.reset(seed=1)
    total, info = 0.0, {"expert_action": 0.0}
    while True:
        _, reward, terminated, truncated, info = env.step(np.array([info["expert_action"]], np.float32))
        total += reward
        if terminated or truncated:
            break
    assert total == pytest.approx(info["progress"], abs=1e-9)


@pytest.mark.parametrize("margin", [0.0, 0.5])
def test_leaving_the_lane_terminates_without_success(margin):
    env = CarilDrivingEnv(route="straight", image_size=SMALL, initial_offset=0.0, lane_margin=margin)
    _, info = env.reset(seed=0)
    limit = env.route.lane_width / 2 + margin
    laterals = []
    while True:
        _, _, terminated, truncated, info = env.step(np.array([0.3], np.float32))
        laterals.append(info["lateral_offset"])
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert info["off_road"] and not info["is_success"] and not info["goal_reached"]
    assert laterals[-1] > limit >= max(laterals[:-1])  # positive steering drifts right


def test_time_limit_truncates():
    env = CarilDrivingEnv(image_size=SMALL, max_steps=5)
    env.reset(seed=0)
    flags = [env.step(np.array([0.0], np.float32))[2:4] for _ in range(5)]
    assert flags == [(False, False)] * 4 + [(False, True)]


def test_same_seed_same_episode_different_seed_different_spawn():
    def episode(seed):
        env = CarilDrivingEnv(image_size=SMALL, initial_offset=0.5, initial_heading=0.05, disturbance_sigma=0.2)
        obs, info = env.reset(seed=seed)
        frames, infos = [obs["pixels"]["front"]], [info]
        for _ in range(30):
            obs, *_, info = env.step(np.array([0.1], np.float32))
            frames.append(obs["pixels"]["front"])
            infos.append(info)
        return frames, infos

    frames_a, infos_a = episode(7)
    frames_b, infos_b = episode(7)
    np.testing.assert_equal(frames_a, frames_b)
    np.testing.assert_equal(infos_a, infos_b)
    spawns = {round(episode(seed)[1][0]["lateral_offset"], 6) for seed in range(4)}
    assert len(spawns) == 4
    assert all(abs(offset) <= 0.5 for offset in spawns)


def test_spawn_offset_stays_inside_the_lane():
    env = CarilDrivingEnv(town="town_b", image_size=SMALL, initial_offset=5.0)
    offsets = [env.reset(seed=seed)[1]["lateral_offset"] for seed in range(30)]
    inside = (env.route.lane_width - 2.0) / 2  # car width 2 m
    assert max(np.abs(offsets)) <= inside + 1e-9
    assert max(np.abs(offsets)) > 0.8 * inside


def test_disturbance_sequence_is_independent_of_actions():
    def disturbances(actions):
        env = CarilDrivingEnv(image_size=SMALL, disturbance_sigma=0.3)
        _, info = env.reset(seed=3)
        assert info["disturbance"] == 0.0 and math.isnan(info["applied_action"])
        values = []
        for action in actions:
            *_, info = env.step(np.array([action], np.float32))
            values.append(info["disturbance"])
            assert info["applied_action"] == pytest.approx(np.clip(np.float32(action) + values[-1], -1, 1))
        return np.array(values)

    rng = np.random.default_rng(0)
    steady = disturbances([0.0] * 40)
    random = disturbances(rng.uniform(-1, 1, 40))
    np.testing.assert_array_equal(steady, random)
    assert np.abs(steady).max() > 0.05
    env = CarilDrivingEnv(image_size=SMALL)
    env.reset(seed=3)
    assert all(env.step(np.array([0.0], np.float32))[-1]["disturbance"] == 0.0 for _ in range(5))


def test_reference_path_runs_from_the_spawn_lane_centre_to_the_goal():
    env = CarilDrivingEnv(route="two_turn", image_size=SMALL, initial_offset=0.5)
    first, infos = run_expert(env, seed=5)
    path = env.reference_path()
    heading = env.route.heading_at(0.0)
    right = np.array([-math.sin(heading), math.cos(heading)])
    np.testing.assert_allclose(path[0], first["position"] - first["lateral_offset"] * right, atol=1e-9)
    assert abs(first["lateral_offset"]) > 0.01
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps.max() <= 0.5 + 1e-9
    assert steps.sum() == pytest.approx(env.route_length, rel=1e-3)
    goal = env.route.position(env.route_length)
    np.testing.assert_allclose(path[-1], goal, atol=1e-9)
    assert np.linalg.norm(infos[-1]["position"] - goal) < env.speed / env.policy_frequency + 0.5
    assert path.shape[1] == 2 and path.dtype == np.float64


def test_info_labels_and_steering_signs():
    env = CarilDrivingEnv(route="straight", image_size=SMALL, initial_offset=0.0, steering_range=0.3)
    _, info = env.reset(seed=0)
    keys = {
        "position", "heading", "lateral_offset", "heading_error", "progress", "progress_fraction",
        "goal_reached", "off_road", "is_success", "expert_steering", "expert_action", "applied_action",
    }  # fmt: skip
    assert keys <= set(info)
    for _ in range(5):
        *_, info = env.step(np.array([1.0], np.float32))
    assert info["lateral_offset"] > 0 and info["heading_error"] > 0  # positive steering turns right
    assert info["expert_steering"] < -0.3  # the expert steers back left, beyond the range...
    assert info["expert_action"] == -1.0  # ...so the label clips
    assert info["expert_action"] == max(-1.0, info["expert_steering"] / 0.3)
    route = env.route
    assert expert_steering(route, route.position(10.0, -0.5), route.heading_at(10.0), 8.0) > 0


def test_ornstein_uhlenbeck_noise_statistics():
    noise = OrnsteinUhlenbeckNoise(theta=0.5, sigma=0.3, dt=0.1, rng=np.random.default_rng(0))
    samples = np.array([noise.sample() for _ in range(40_000)])
    assert samples.std() == pytest.approx(0.3 / math.sqrt(2 * 0.5), rel=0.1)
    lag = round(1 / (0.5 * 0.1))  # one correlation time
    assert np.corrcoef(samples[:-lag], samples[lag:])[0, 1] == pytest.approx(math.exp(-1), abs=0.1)
    noise.reset()
    assert noise.value == 0.0
    with pytest.raises(ValueError):
        OrnsteinUhlenbeckNoise(theta=0.1, sigma=-1.0, dt=0.1, rng=np.random.default_rng(0))


@pytest.mark.parametrize(
    ("kwargs", "named"),
    [
        ({"town": "town_z"}, ["town_a", "town_b", "town_c"]),
        ({"route": "loop"}, list(ROUTE_NAMES)),
        ({"camera": "side"}, ["front", "bev"]),
        ({"palette": "neon"}, list(PALETTES)),
        ({"image_size": (160,)}, ["height, width", "16", "1024"]),
        ({"image_size": (8, 8)}, ["height, width", "16", "1024"]),
        ({"image_size": (64.5, 64)}, ["height, width"]),
        ({"speed": -1.0}, ["speed"]),
        ({"max_steps": 0}, ["max_steps"]),
        ({"render_mode": "human"}, ["rgb_array"]),
    ],
)
def test_invalid_arguments_name_the_valid_choices(kwargs, named):
    with pytest.raises(ValueError) as error:
        CarilDrivingEnv(**kwargs)
    for name in named:
        assert name in str(error.value)


def test_towns_differ_and_routes_are_arcs_away_from_the_axes():
    widths = {town: build_route(town, "one_turn").lane_width for town in TOWNS}
    assert len(set(widths.values())) == len(TOWNS)
    turns = set()
    for town in TOWNS:
        for name in ROUTE_NAMES:
            route = build_route(town, name)
            path = route.centre_line
            assert path[:, 1].mean() > 50 and path[:, 0].mean() > 50
            headings = np.unwrap([route.heading_at(p) for p in np.linspace(0, route.length, 400)])
            assert np.abs(np.diff(headings)).max() < 0.05  # no kinks
            if name in ("one_turn", "two_turn"):
                turn = np.diff(headings)
                turns |= {"right" if t > 0 else "left" for t in turn if abs(t) > 1e-3}
                assert abs(headings[-1] - headings[0]) == pytest.approx(
                    math.pi / 2 if name == "one_turn" else 0, abs=1e-6
                )
    assert turns == {"left", "right"}
