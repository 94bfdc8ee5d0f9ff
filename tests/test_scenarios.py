"""The scenario generator and the world config: deterministic, inside their ranges, one home."""

import dataclasses
import math

import numpy as np
import pytest
from highway_env.vehicle.kinematics import Vehicle

from caril_policy.sim import CarilDrivingEnv, World, draw_scenario, draw_scenarios, paper_scenarios
from caril_policy.sim.roads import Straight, Turn, route_from_spec
from caril_policy.sim.scenarios import DISTRIBUTIONS, MAX_TOTAL_TURN
from caril_policy.sim.world import MAX_SPEED


def test_same_seed_same_scenario_other_seed_or_stream_other_scenario():
    first = draw_scenarios("train", 5, base_seed=3)
    assert first == draw_scenarios("train", 5, base_seed=3)
    assert draw_scenario("train", 2, base_seed=3) == first[2]  # drawn alone or in a list: the same
    assert draw_scenarios("train", 5, base_seed=4) != first
    recorded = draw_scenarios("train", 5, base_seed=3, stream="record")
    assert not {s.route for s in recorded} & {s.route for s in first}  # test roads are never recorded ones
    assert len({s.seed for s in first}) == 5 and len({s.route for s in first}) == 5


@pytest.mark.parametrize("name", list(DISTRIBUTIONS))
def test_scenarios_stay_inside_their_documented_ranges(name):
    spec = DISTRIBUTIONS[name]
    for scenario in draw_scenarios(name, 200):
        route = scenario.route
        assert spec.lane_width[0] <= route.lane_width <= spec.lane_width[1]
        turns = [s for s in route.segments if isinstance(s, Turn)]
        assert spec.turns[0] <= len(turns) <= spec.turns[1]
        assert all(spec.radius[0] <= t.radius <= spec.radius[1] for t in turns)
        assert all(spec.degrees[0] <= t.degrees <= spec.degrees[1] for t in turns)
        straights = [s.length for s in route.segments[1:] if isinstance(s, Straight)]
        assert all(spec.straight[0] <= length <= spec.straight[1] for length in straights)
        signed = np.cumsum([t.degrees * (1 if t.direction == "right" else -1) for t in turns])
        assert np.abs(signed).max() <= MAX_TOTAL_TURN  # the road never turns back on itself
        assert scenario.route_type == ("one_turn", "two_turn", "three_turn")[len(turns) - 1]


def test_held_out_roads_are_tighter_and_wider_than_training_roads():
    train, held_out = DISTRIBUTIONS["train"], DISTRIBUTIONS["held_out"]
    assert held_out.radius[1] < train.radius[0]
    assert held_out.lane_width[0] >= train.lane_width[1]


def test_expert_drives_scenario_roads_and_the_env_reset_seed_fixes_the_spawn():
    scenario = draw_scenario("held_out", 0)
    env = CarilDrivingEnv(route=scenario.route, world=World(image_size=(16, 16), initial_offset=0.3))
    _, info = env.reset(seed=scenario.seed)
    spawn = info["lateral_offset"]
    assert env.reset(seed=scenario.seed)[1]["lateral_offset"] == spawn
    while True:
        _, _, terminated, truncated, info = env.step(np.array([info["expert_action"]], dtype=np.float32))
        if terminated or truncated:
            break
    assert info["is_success"]
    assert env.route_length == pytest.approx(route_from_spec(scenario.route).length)


def test_paper_suite_is_the_three_routes_of_the_town_with_seeds_per_trial():
    suite = paper_scenarios("town_b", trials=3, base_seed=10)
    assert [s.route.name for s in suite] == ["straight"] * 3 + ["one_turn"] * 3 + ["two_turn"] * 3
    assert [s.seed for s in suite[:3]] == [10, 11, 12] and len({s.key for s in suite}) == 9


def test_world_round_trips_and_names_bad_settings():
    world = World(image_size=(32, 48), palette="dusk", disturbance_sigma=0.1)
    assert World.from_dict(world.to_dict()) == world
    assert world.replace(speed=5.0).speed == 5.0 and world.speed == 8.0
    with pytest.raises(ValueError, match="unknown world setting"):
        world.replace(sped=5.0)
    with pytest.raises(ValueError, match="unknown palette"):
        World(palette="night")
    with pytest.raises(dataclasses.FrozenInstanceError):
        world.speed = 1.0  # type: ignore[misc]
    assert MAX_SPEED == Vehicle.MAX_SPEED
    assert World().steering_range == pytest.approx(math.radians(30))


def test_tune_scenarios_never_overlap_the_evaluation_or_recorded_ones():
    """Every distribution and every shift-axis level, several base seeds: no road and no episode seed of the tune
    stream is an evaluation (or recorded) one; the paper's fixed routes have no tune stream."""
    from caril_policy.evaluation.closed_loop.conditions import AXES, CONDITIONS

    conditions = [c for c in CONDITIONS.values() if c.suite != "paper"]
    conditions += [axis.condition(level) for axis in AXES.values() for level in range(1, len(axis.levels) + 1)]
    for condition in conditions:
        for base_seed in (0, 1, 7):
            tune = condition.scenarios(60, base_seed, "town_b", 1, stream="tune")
            others = [
                s for stream in ("eval", "record") for s in condition.scenarios(60, base_seed, "town_b", 1, stream)
            ]
            assert not {s.route for s in tune} & {s.route for s in others}, condition.name
            assert not {s.seed for s in tune} & {s.seed for s in others}, condition.name
    with pytest.raises(ValueError, match="no tune stream"):
        CONDITIONS["paper"].scenarios(3, 0, "town_b", 1, stream="tune")
    with pytest.raises(ValueError, match="unknown scenario stream 'tuning'"):
        draw_scenario("train", 0, stream="tuning")
