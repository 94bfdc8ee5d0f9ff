"""The shift axes: level 0 is the training distribution, each level moves only its factor, the expert drives
every level, the camera degradations and lighting blends, and the run-aware test against pooled McNemar."""

import dataclasses

import numpy as np
import pandas as pd
import pytest

from caril_policy.evaluation.analysis.statistics import adjust_pairs, run_aware_p
from caril_policy.evaluation.closed_loop.arms import ARMS
from caril_policy.evaluation.closed_loop.conditions import (
    AXES,
    CONDITIONS,
    NOMINAL,
    axis_levels,
    check_conditions,
    driven_axes,
)
from caril_policy.evaluation.closed_loop.experiment import paired_arms
from caril_policy.evaluation.closed_loop.rollout import run_trials
from caril_policy.sim import CarilDrivingEnv, World, draw_scenarios
from caril_policy.sim.raster import PALETTES, palette_colors
from caril_policy.sim.roads import Turn

WORLD = World(steering_range=np.radians(30))  # the demo's steering range
SCENARIOS = 4


def _changes(level, base_scenarios, world: World) -> set[str]:
    """What differs between a level and level 0: world fields and scenario attributes."""
    changed = set(world.differences(level.world(world), [f.name for f in dataclasses.fields(World)]))
    for mine, base in zip(level.scenarios(SCENARIOS, 0, "town_b", 1), base_scenarios, strict=True):
        if mine.seed != base.seed:
            changed.add("seed")
        if mine.route.lane_width != base.route.lane_width:
            changed.add("lane_width")
        for segment, other in zip(mine.route.segments, base.route.segments, strict=True):
            for field in dataclasses.fields(segment):
                if getattr(segment, field.name) != getattr(other, field.name):
                    changed.add(field.name)
    return changed


def test_level_0_of_every_axis_is_the_training_distribution():
    nominal = CONDITIONS[NOMINAL]
    assert nominal.world(WORLD) == WORLD and nominal.distribution_changes == {}
    trained = draw_scenarios("train", SCENARIOS, 0)
    for axis in AXES.values():
        assert axis.condition(0) is nominal and len(axis.levels) >= 4
        assert nominal.scenarios(SCENARIOS, 0, "town_b", 1) == trained


@pytest.mark.parametrize("name", list(AXES))
def test_each_level_changes_only_its_factor(name):
    base = CONDITIONS[NOMINAL].scenarios(SCENARIOS, 0, "town_b", 1)
    changed = [_changes(level, base, WORLD) for level in axis_levels(AXES[name])[1:]]
    assert all(len(c) == 1 for c in changed), changed  # one factor per level ...
    assert len(set().union(*changed)) == 1, changed  # ... the same for every level of the axis


def test_a_curvature_level_is_the_same_road_with_tighter_turns():
    base, tight = (AXES["curvature"].condition(k).scenarios(SCENARIOS, 0, "town_b", 1) for k in (0, 4))
    for a, b in zip(base, tight, strict=True):
        turns = [(s, t) for s, t in zip(a.route.segments, b.route.segments, strict=True) if isinstance(s, Turn)]
        assert turns and all(t.radius == pytest.approx(0.6 * s.radius, abs=0.2) for s, t in turns)
        assert min(t.radius for _, t in turns) >= 12.0


def test_named_conditions_are_levels_and_are_driven_once():
    chosen = check_conditions(["disturbance", "dusk", "lighting"])
    names = [c.name for c in chosen]
    assert "disturbed" in names and "disturbance:4" not in names  # the level is the named condition
    assert "dusk" in names and "lighting:3" not in names and len(names) == len(set(names))
    axes = driven_axes(chosen)
    assert axes["disturbance"][4].name == "disturbed" and axes["lighting"][3].name == "dusk"
    assert list(axes["disturbance"]) == [0, 1, 2, 3, 4] and axes["lighting"][0].name == NOMINAL
    with pytest.raises(ValueError, match="unknown condition 'curvature:9'"):
        check_conditions(["curvature:9"])


def test_the_expert_arm_drives_every_level_without_a_departure():
    """The ceiling: every level of every axis is drivable (none is reported as a policy failure)."""
    for axis in AXES.values():
        for level in axis_levels(axis)[1:]:
            scenarios = level.scenarios(3, 0, "town_b", 1)
            trials = run_trials(ARMS["expert"].build(None), scenarios, level.world(WORLD), [0] * len(scenarios))
            assert not any(t.off_road for t in trials) and all(t.goal_reached for t in trials), level.name
            log = trials[0].steps
            assert np.allclose(log["policy_action"], log["expert_steering"], atol=1e-6)  # float32 actions


def test_camera_degradations_are_the_same_per_seed_and_grow_with_severity():
    def first_frame(corruption: str, seed: int = 3) -> np.ndarray:
        env = CarilDrivingEnv(world=WORLD.replace(corruption=corruption))
        return env.reset(seed=seed)[0]["pixels"]["front"].astype(float)

    clean = first_frame("none")
    for kind in ("blur", "noise", "occlusion"):
        frames = [first_frame(f"{kind}:{k}") for k in (1, 2, 3, 4)]
        assert np.array_equal(frames[1], first_frame(f"{kind}:2"))  # the episode's seed fixes it
        distances = [np.abs(frame - clean).mean() for frame in frames]
        assert 0 < distances[0] < distances[-1], (kind, distances)
    assert not np.array_equal(first_frame("noise:2", seed=3), first_frame("noise:2", seed=4))
    with pytest.raises(ValueError, match="unknown corruption 'fog:1'"):
        World(corruption="fog:1")


def test_lighting_blends_run_from_day_through_dusk_and_past_it():
    assert palette_colors("dusk:0") == PALETTES["default"] and palette_colors("dusk:1") == PALETTES["dusk"]
    brightness = [np.mean(palette_colors(f"dusk:{t}").road) for t in (0, 0.5, 1, 1.5)]
    assert brightness == sorted(brightness, reverse=True)
    for bad in ("dusk:3", "dusk:x", "night"):
        with pytest.raises(ValueError, match="unknown palette"):
            World(palette=bad)


def _trials(departures: dict[str, tuple[int, int]], n: int = 100) -> pd.DataFrame:
    """Runs with ``(a's, b's)`` departures on ``n`` scenarios each; a departs on the first scenarios, b on the
    last ones (so the discordant pairs are as many as the departures)."""
    rows = []
    for run, (a, b) in departures.items():
        for i in range(n):
            key = {"run": run, "scenario": f"s{i:03d}", "frechet": 0.0}
            rows += [key | {"arm": "a", "departure": i < a}, key | {"arm": "b", "departure": i >= n - b}]
    return pd.DataFrame(rows)


def test_the_run_aware_test_is_not_fooled_by_one_run_where_pooled_mcnemar_is():
    """One run's a departs far less, the two others' slightly more: pooled McNemar is significant, the runs
    disagree, and the run-aware test says so."""
    disagree = paired_arms(_trials({"r1": (0, 60), "r2": (20, 5), "r3": (20, 5)}), "a", "b")
    assert disagree["mcnemar_p"] < 0.01 and disagree["run_p"] > 0.3
    agree = paired_arms(_trials({"r1": (5, 30), "r2": (8, 28), "r3": (6, 33)}), "a", "b")
    assert agree["mcnemar_p"] < 0.01 and agree["run_p"] < 0.01
    conditions = {"held_out": {"paired": {"a__vs__b": disagree}}}
    adjust_pairs(conditions, {}, set())
    assert disagree["family"] == "secondary" and disagree["p_adjusted"] == pytest.approx(disagree["run_p"])
    assert run_aware_p([0.1], 100) is None and run_aware_p([0.0, 0.0, 0.0], 100) == 1.0
    assert 0 < run_aware_p([0.05, 0.05, 0.05], 100) < 0.05  # exact agreement: finite, judged per scenario
