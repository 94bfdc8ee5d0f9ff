"""caril-dagger through its console script on a real pipeline (caril-collect -> caril-prepare ->
lerobot-train): labels within the budget with their mirrored copies, an aggregated dataset LeRobot loads and
lerobot-train trains from scratch on every frame of, provenance columns outside ``observation.*``, random and
confidence labels from the same visits, rounds never driving an evaluation road, and a resumed round writing
the same dataset."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from lerobot.datasets import LeRobotDataset

from caril_policy.caril_metadata import read_caril_metadata
from caril_policy.dagger import cli as dagger_cli
from caril_policy.dagger.rounds import TEST_INTERRUPT_ENV, Settings, evaluation_scenarios, round_scenarios
from caril_policy.dagger.strategies import parse_strategy
from caril_policy.data.lerobot_io import data_files, read_columns
from caril_policy.data.metadata import (
    DAGGER_EXPERT_KEY,
    DAGGER_ROUND_KEY,
    DAGGER_SCORE_KEY,
    LANE_KEY,
    POSE_KEY,
    SOURCE_FLIPPED_KEY,
)
from caril_policy.evaluation.closed_loop.conditions import AXES, CONDITIONS
from caril_policy.evaluation.reporting.readme import dagger_page, store_records
from caril_policy.steering import bin_edges, mirror_bin, steering_labels

BIN = Path(sys.executable).parent
ROOT = Path(__file__).parents[1]
CONFIDENCE = "confidence:one_minus_max_p"
HG_DAGGER = "hg_dagger:one_minus_max_p"
STRATEGIES = ("bc", "dagger", HG_DAGGER, CONFIDENCE, "random")
BUDGET = 30
COPIES = 2  # --label-copies: each round's labels join the aggregate twice


def run(command: str, *args, env=None, check=True) -> subprocess.CompletedProcess:
    result = subprocess.run([str(BIN / command), *map(str, args)], capture_output=True, text=True, timeout=900, env=env)
    if check:
        assert result.returncode == 0, f"{command} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("dagger")
    collect = ("--scenarios", "train", "--max-steps", 50, "--image-size", 64, "--steering-range", 30)
    run("caril-collect", "--output", work / "raw", "--episodes", 4, "--workers", 2, *collect)
    run("caril-collect", "--output", work / "val", "--episodes", 2, "--workers", 1, "--seed", 1, *collect)
    run("caril-prepare", "--input", work / "raw", "--output", work / "prepared", "--train-towns", "",
        "--split-towns", "train")  # fmt: skip
    run(
        "lerobot-train", f"--config_path={ROOT / 'configs' / 'train_quickstart.json'}",
        f"--dataset.root={work / 'prepared' / 'train'}", f"--output_dir={work / 'train'}",
        "--steps=4", "--save_freq=4", "--batch_size=64", "--log_freq=2",
    )  # fmt: skip
    return work


def dagger_args(work: Path, output: Path, strategies: str) -> list:
    return [
        "--checkpoint", work / "train", "--dataset", work / "prepared" / "train", "--val-dataset", work / "val",
        "--output", output, "--strategies", strategies, "--rounds", 1, "--labels-per-round", BUDGET,
        "--label-copies", COPIES, "--scenarios-per-round", 2, "--steps-per-round", 2, "--eval-scenarios", 2,
        "--max-steps", 40, "--mc-passes", 3,
    ]  # fmt: skip


@pytest.fixture(scope="module")
def compared(trained) -> Path:
    output = trained / "compared"
    run("caril-dagger", *dagger_args(trained, output, ",".join(STRATEGIES)))
    return output


def test_every_strategy_labels_within_the_budget_and_is_compared_paired(compared):
    results = json.loads((compared / "results.json").read_text())
    assert results["setting"] | {"name": "deployment", "target": "held_out"} == results["setting"]
    assert results["training"]["mode"] == "from_scratch" and set(results["strategies"]) == set(STRATEGIES)
    for entry in results["strategies"].values():
        start, first = entry["rounds"]
        assert (
            start["labels"] == start["expert_burden"] == 0 and start["departures"] == results["initial"]["departures"]
        )
        assert list(first["per_run"]) == ["train"] and first["n"] == 2 and len(first["ci95"]) == 2
        assert 0 < first["labels"] <= BUDGET and first["labels"] <= first["visited"]
    rounds = {name: entry["rounds"][1] for name, entry in results["strategies"].items()}
    assert rounds["bc"]["visited_expert_share"] == 1.0 and rounds["bc"]["expert_burden"] == 2 * rounds["bc"]["labels"]
    for name in ("dagger", CONFIDENCE, "random"):
        assert rounds[name]["visited_expert_share"] == 0.0 and rounds[name]["expert_burden"] == rounds[name]["labels"]
    hg = rounds[HG_DAGGER]  # only take-over states are labelled, and the expert drove at least those
    assert hg["labels_expert_driving"] == hg["labels"] and hg["expert_burden"] >= 2 * hg["labels"]
    assert set(results["paired"]) == {f"{a}__vs__{b}" for i, a in enumerate(STRATEGIES) for b in STRATEGIES[i + 1 :]}
    for pair in [*results["paired"].values(), *results["against_start"].values()]:
        assert {"rescued", "lost", "mcnemar_p", "run_p", "p_adjusted", "departure_difference"} <= set(pair)
        assert pair["family"] == "secondary" and pair["n_pairs"] == 2
    report = (compared / "report.md").read_text()
    assert "Sanity check" in report and "Benjamini-Hochberg" in report
    for figure in ("dagger.png", "dagger_burden.png"):
        assert figure in report and (compared / figure).stat().st_size > 0


def test_a_round_trains_from_scratch_on_every_frame_of_the_aggregate_with_mirrored_labels(trained, compared):
    round_dir = compared / "train" / "confidence_one_minus_max_p" / "round_1"
    dataset = LeRobotDataset("local/round_1", root=round_dir / "dataset")
    labels = LeRobotDataset("local/labels", root=round_dir / "labels")
    base = LeRobotDataset("local/base", root=trained / "prepared" / "train")
    record = json.loads((round_dir / "dataset" / "meta" / "caril.json").read_text())["dagger"]["rounds"][0]
    # each label and its mirror, COPIES times (the round's weight in the uniform sampler)
    assert dataset.meta.total_frames == base.meta.total_frames + COPIES * 2 * record["labels"]
    assert dataset.meta.total_episodes == base.meta.total_episodes + COPIES * labels.meta.total_episodes
    assert record["label_copies"] == COPIES and f"appended {COPIES} times" in record["sampler"]
    training = json.loads((compared / "results.json").read_text())["training"]
    assert training["label_copies"] == COPIES and training["sampler"] == record["sampler"]
    provenance = {DAGGER_ROUND_KEY, DAGGER_SCORE_KEY, DAGGER_EXPERT_KEY}
    assert provenance <= set(dataset.meta.features) and provenance <= set(dataset.meta.stats)
    assert not any(key.startswith("observation.") for key in provenance)
    columns = read_columns(round_dir / "dataset", [DAGGER_ROUND_KEY, DAGGER_SCORE_KEY, DAGGER_EXPERT_KEY])
    added = columns[DAGGER_ROUND_KEY].reshape(-1) == 1
    assert added.sum() == COPIES * 2 * record["labels"] and not added[: base.meta.total_frames].any()
    assert np.isnan(columns[DAGGER_SCORE_KEY].reshape(-1)[~added]).all()
    assert columns[DAGGER_EXPERT_KEY].reshape(-1)[~added].all()
    scores = columns[DAGGER_SCORE_KEY].reshape(-1)[added]
    assert np.isfinite(scores).all() and 0 <= scores.min() <= scores.max() <= 1
    # the mirrored copies: image reversed, steering and lane negated, classes mirrored, the pose kept
    rows = read_columns(round_dir / "labels", ["action", LANE_KEY, POSE_KEY, SOURCE_FLIPPED_KEY, "episode_index"])
    flipped = rows[SOURCE_FLIPPED_KEY].reshape(-1)
    assert flipped.sum() == (~flipped).sum() == record["labels"]
    for key, sign in (("action", -1), (LANE_KEY, -1), (POSE_KEY, 1)):
        np.testing.assert_array_equal(rows[key][flipped], sign * rows[key][~flipped])
    config = json.loads((round_dir / "train" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    edges = bin_edges(config["num_bins"])
    action = torch.from_numpy(rows["action"].reshape(-1).astype(np.float32))
    classes = steering_labels(action, config["steering_scale"], edges)
    assert torch.equal(
        classes[torch.from_numpy(flipped)], mirror_bin(classes[torch.from_numpy(~flipped)], len(edges) - 1)
    )
    first_mirror = int(np.flatnonzero(flipped)[0])
    original, mirror = labels[0]["observation.images.front"], labels[first_mirror]["observation.images.front"]
    assert torch.equal(mirror, original.flip(-1))
    # lerobot-train trained a fresh network (the base run's recipe) on at least every frame of the aggregate
    checkpoint = round_dir / "train" / "checkpoints" / "last" / "pretrained_model"
    train_config = json.loads((checkpoint / "train_config.json").read_text())
    base_config = json.loads(
        (trained / "train" / "checkpoints" / "last" / "pretrained_model" / "train_config.json").read_text()
    )
    assert Path(train_config["dataset"]["root"]) == (round_dir / "dataset").resolve()
    assert train_config["policy"]["pretrained_path"] is None and train_config["seed"] == base_config["seed"]
    assert train_config["batch_size"] == base_config["batch_size"]
    assert train_config["steps"] == max(2, math.ceil(dataset.meta.total_frames / train_config["batch_size"]))
    item = dataset[dataset.meta.total_frames - 1]
    assert item["observation.images.front"].shape == (3, 64, 64) and bool(item[DAGGER_ROUND_KEY] == 1)


def test_each_round_measures_both_heads_on_its_new_labels_before_and_after_training(compared):
    results = json.loads((compared / "results.json").read_text())
    for name, entry in results["strategies"].items():
        here = compared / "train" / name.replace(":", "_") / "round_1"
        fit = json.loads((here / "fit.json").read_text())["label_fit"]
        labels = LeRobotDataset("local/labels", root=here / "labels")
        aggregate = LeRobotDataset("local/aggregate", root=here / "dataset")
        assert fit["frames"] == len(labels) == 2 * entry["rounds"][1]["labels_round"]  # with the mirrored copies
        assert fit["share_of_batches"] == pytest.approx(COPIES * len(labels) / aggregate.meta.total_frames)
        limit = 2 / read_caril_metadata(here / "dataset")["steering_scale"]  # both heads clip to [-1, 1]
        for when in ("before", "after"):
            assert 0 <= fit[when]["class_accuracy"] <= 1 and 0 < fit[when]["steering_mae"] <= limit
        assert fit["before"] != fit["after"], name  # a fresh network trained on the aggregate
        assert entry["rounds"][1]["label_fit"] == {"runs": 1, **fit}
        train_log = (here / "train.log").read_text()
        assert "CARIL frame cache for" in train_log and "not cached" not in train_log  # the NaN scores included
    assert "Did the rounds learn their labels?" in (compared / "report.md").read_text()


def test_random_and_confidence_label_different_states_of_the_same_visits(compared):
    round_dirs = {name: compared / "train" / name.replace(":", "_") / "round_1" for name in ("random", CONFIDENCE)}
    records = {
        name: json.loads((d / "labels" / "meta" / "dagger_round.json").read_text()) for name, d in round_dirs.items()
    }
    assert records["random"]["visited"] == records[CONFIDENCE]["visited"]  # the same policy on the same roads
    assert records["random"]["labels"] == records[CONFIDENCE]["labels"] == BUDGET
    states = {}
    for name, d in round_dirs.items():
        rows = read_columns(d / "labels", [POSE_KEY, SOURCE_FLIPPED_KEY])
        states[name] = {tuple(pose) for pose in rows[POSE_KEY][~rows[SOURCE_FLIPPED_KEY].reshape(-1)].tolist()}
    assert states["random"] != states[CONFIDENCE]
    assert np.isnan(read_columns(round_dirs["random"] / "labels", [DAGGER_SCORE_KEY])[DAGGER_SCORE_KEY]).all()


def _settings(target: str, seed: int) -> Settings:
    return Settings(
        runs=(), dataset="", val_dataset=None, strategies=("bc",), rounds=3, budget=1, label_copies=1,
        scenarios_per_round=10,
        target=target, training="from_scratch", steps=None, warm_start_lr=1e-4, warm_start_epochs=1.0,
        eval_scenarios=30, handover_rate=0.1, hold=10, mc_passes=2, max_steps=None, seed=seed,
    )  # fmt: skip


def test_rounds_never_drive_a_road_of_the_targets_evaluation():
    """Every target (each condition but the paper's, each axis level) and several seeds: the rounds' adapt
    roads are not evaluation roads, and the evaluation is caril-eval's scenarios of that condition."""
    targets = [name for name, c in CONDITIONS.items() if c.suite != "paper"]
    targets += [f"{axis}:{k}" for axis in AXES for k in range(1, len(AXES[axis].levels) + 1)]
    for target in targets:
        for seed in (0, 5):
            settings = _settings(target, seed)
            driven = [s for r in range(1, settings.rounds + 1) for s in round_scenarios(settings, r)]
            evaluated = evaluation_scenarios(settings)
            assert len({s.route for s in driven}) == 30, target
            assert not {s.route for s in driven} & {s.route for s in evaluated}, target
            assert not {s.seed for s in driven} & {s.seed for s in evaluated}, target
    held_out = evaluation_scenarios(_settings("held_out", 0))
    assert held_out == CONDITIONS["held_out"].scenarios(30, 0, "town_b", 1)


def test_a_resumed_round_writes_the_same_dataset_as_an_uninterrupted_one(trained, compared, tmp_path, capsys):
    output = tmp_path / "resumed"
    args = dagger_args(trained, output, CONFIDENCE)
    killed = run("caril-dagger", *args, env={**os.environ, TEST_INTERRUPT_ENV: f"{CONFIDENCE}:1:labels"}, check=False)
    assert killed.returncode == -9
    round_dir = output / "train" / "confidence_one_minus_max_p" / "round_1"
    assert (round_dir / "labels").is_dir() and not (round_dir / "dataset").exists()
    for extra, message in (((), "--resume"), (("--resume", "--labels-per-round", "5"), "other settings (budget")):
        with pytest.raises(SystemExit) as refused:  # refused in-process: the same parser, no interpreter start
            dagger_cli.main([*map(str, args), *extra])
        assert refused.value.code == 2 and message in capsys.readouterr().err
    run("caril-dagger", *args, "--resume")
    first = json.loads((output / "results.json").read_text())["timing"]
    assert dagger_cli.main([*map(str, args), "--resume"]) == 0  # nothing left to do: the results, the time added
    again = json.loads((output / "results.json").read_text())["timing"]
    # A resume with nothing left to do takes less than the 0.1 s the seconds are rounded to (its imports come
    # before the clock starts), so the seconds may stay the same; the invocation is counted.
    assert first["invocations"] == 1 and again["invocations"] == 2 and again["seconds"] >= first["seconds"]
    reference = compared / "train" / "confidence_one_minus_max_p" / "round_1" / "dataset"
    for name in ("dataset", "labels"):
        got = pd.concat(pd.read_parquet(f) for f in data_files(round_dir / name))
        want = pd.concat(pd.read_parquet(f) for f in data_files(reference.parent / name))
        pd.testing.assert_frame_equal(got.reset_index(drop=True), want.reset_index(drop=True))


def test_strategies_choose_their_labels():
    visits = [{"score": s, "expert_driving": d} for s, d in ((0.1, False), (0.9, True), (0.3, True), (0.8, False))]
    assert parse_strategy("dagger").select(visits, 3) == [0, 1, 2]
    assert parse_strategy("bc").select(visits, 10) == [0, 1, 2, 3]
    assert parse_strategy(CONFIDENCE).select(visits, 2) == [1, 3]  # the two least confident, in visit order
    assert parse_strategy(HG_DAGGER).select(visits, 10) == [1, 2]  # the take-over states only
    scores = np.random.default_rng(0).random(200)
    many = [{"score": s} for s in scores]
    drawn = parse_strategy("random").select(many, 20, (0, 1, 1))
    assert (
        drawn
        == parse_strategy("random").select(many, 20, (0, 1, 1))
        != parse_strategy("random").select(many, 20, (0, 1, 2))
    )
    assert len(set(drawn)) == 20 and drawn == sorted(drawn) and drawn != parse_strategy(CONFIDENCE).select(many, 20)
    for name, message in (
        ("confidence:ensemble_std", "unknown score"),
        ("hg_dagger:x", "unknown score"),
        ("thrifty", "unknown strategy"),
    ):
        with pytest.raises(ValueError, match=message):
            parse_strategy(name)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (("--strategies", "dagger,nope"), "unknown strategy 'nope'"),
        (("--rounds", 0), "--rounds must be at least 1"),
        (("--label-copies", 0), "--label-copies must be at least 1"),
        (("--target", "paper"), "--target 'paper' drives the paper's fixed routes"),
        (("--training", "fast"), "unknown --training 'fast'"),
        (("--handover-rate", 1.5), "--handover-rate must be in"),
        (("--val-dataset", "/nonexistent"), "--val-dataset: no LeRobot dataset at /nonexistent"),
    ],
)
def test_bad_input_is_refused_before_any_work(trained, tmp_path, extra, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        dagger_cli.main([*map(str, dagger_args(trained, tmp_path / "out", CONFIDENCE)), *map(str, extra)])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_hg_dagger_needs_a_validation_set(trained, tmp_path, capsys):
    args = [str(a) for a in dagger_args(trained, tmp_path / "out", HG_DAGGER)]
    index = args.index("--val-dataset")
    with pytest.raises(SystemExit):
        dagger_cli.main(args[:index] + args[index + 2 :])
    assert "need --val-dataset" in capsys.readouterr().err


def test_the_results_page_is_generated_from_the_run(compared, tmp_path):
    run = tmp_path / "run"
    (run / "eval" / "figures").mkdir(parents=True)
    (run / "eval" / "results.json").write_text("{}")
    (run / "dagger").symlink_to(compared)
    results_dir = tmp_path / "docs" / "results"
    store_records("demo", run, results_dir)
    text = dagger_page(results_dir / "dagger")
    results = json.loads((compared / "results.json").read_text())
    assert f"| bc | 1 | {results['strategies']['bc']['rounds'][1]['labels']:.0f} |" in text
    assert "McNemar" in text and "![dagger](dagger/dagger.png)" in text and "dagger/dagger_burden.png" in text
    assert (results_dir / "dagger" / "dagger.png").is_file() and (
        results_dir / "dagger" / "dagger_burden.png"
    ).is_file()
