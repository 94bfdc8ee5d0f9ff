"""caril-dagger through its console script on a real pipeline (caril-collect -> caril-prepare ->
lerobot-train): labels within the budget, an aggregated dataset LeRobot loads and lerobot-train trains,
provenance columns outside ``observation.*``, and a resumed round writing the same dataset."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from lerobot.datasets import LeRobotDataset

from caril_policy.dagger import cli as dagger_cli
from caril_policy.dagger.rounds import TEST_INTERRUPT_ENV
from caril_policy.dagger.strategies import parse_strategy
from caril_policy.data.lerobot_io import data_files, read_columns
from caril_policy.data.metadata import DAGGER_EXPERT_KEY, DAGGER_ROUND_KEY, DAGGER_SCORE_KEY
from caril_policy.evaluation.reporting.readme import dagger_page, store_records

BIN = Path(sys.executable).parent
ROOT = Path(__file__).parents[1]
CONFIDENCE = "confidence:one_minus_max_p"
BUDGET = 30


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
        "--steps=4", "--save_freq=4", "--batch_size=16", "--log_freq=2",
    )  # fmt: skip
    return work


def dagger_args(work: Path, output: Path, strategies: str) -> list:
    return [
        "--checkpoint", work / "train", "--dataset", work / "prepared" / "train", "--val-dataset", work / "val",
        "--output", output, "--strategies", strategies, "--rounds", 1, "--labels-per-round", BUDGET,
        "--scenarios-per-round", 2, "--steps-per-round", 2, "--eval-scenarios", 2, "--max-steps", 40,
        "--mc-passes", 3,
    ]  # fmt: skip


@pytest.fixture(scope="module")
def compared(trained) -> Path:
    output = trained / "compared"
    run("caril-dagger", *dagger_args(trained, output, f"bc,dagger,{CONFIDENCE}"))
    return output


def test_every_strategy_labels_within_the_budget_and_is_compared_paired(compared):
    results = json.loads((compared / "results.json").read_text())
    assert set(results["strategies"]) == {"bc", "dagger", CONFIDENCE}
    for entry in results["strategies"].values():
        start, first = entry["rounds"]
        assert start["labels"] == 0 and start["departures"] == results["initial"]["departures"]
        assert list(first["per_run"]) == ["train"]
        assert 0 < first["labels"] <= BUDGET and first["labels"] <= first["visited"]
        assert first["n"] == 2 and len(first["ci95"]) == 2
    assert results["strategies"]["bc"]["rounds"][1]["visited_expert_share"] == 1.0
    assert results["strategies"]["dagger"]["rounds"][1]["visited_expert_share"] == 0.0
    assert set(results["paired"]) == {f"{CONFIDENCE}__vs__bc", f"{CONFIDENCE}__vs__dagger", "dagger__vs__bc"}
    assert {"rescued", "lost", "mcnemar_p"} <= set(results["paired"]["dagger__vs__bc"])
    assert set(results["against_start"]) == set(results["strategies"])
    assert results["against_start"]["bc"]["n_pairs"] == 2
    report = (compared / "report.md").read_text()
    assert "McNemar" in report and "dagger.png" in report and (compared / "dagger.png").stat().st_size > 0


def test_the_aggregated_dataset_loads_keeps_provenance_out_of_observations_and_trained(trained, compared):
    round_dir = compared / "train" / "confidence_one_minus_max_p" / "round_1"
    dataset = LeRobotDataset("local/round_1", root=round_dir / "dataset")
    base = LeRobotDataset("local/base", root=trained / "prepared" / "train")
    record = json.loads((round_dir / "dataset" / "meta" / "caril.json").read_text())["dagger"]["rounds"][0]
    assert dataset.meta.total_frames == base.meta.total_frames + record["labels"]
    assert dataset.meta.total_episodes == base.meta.total_episodes + 2
    provenance = {DAGGER_ROUND_KEY, DAGGER_SCORE_KEY, DAGGER_EXPERT_KEY}
    assert provenance <= set(dataset.meta.features)
    assert not any(key.startswith("observation.") for key in provenance)
    assert provenance <= set(dataset.meta.stats)
    columns = read_columns(round_dir / "dataset", [DAGGER_ROUND_KEY, DAGGER_SCORE_KEY, DAGGER_EXPERT_KEY])
    added = columns[DAGGER_ROUND_KEY].reshape(-1) == 1
    assert added.sum() == record["labels"] and not added[: base.meta.total_frames].any()
    assert np.isnan(columns[DAGGER_SCORE_KEY].reshape(-1)[~added]).all()
    assert columns[DAGGER_EXPERT_KEY].reshape(-1)[~added].all()
    assert columns[DAGGER_EXPERT_KEY].reshape(-1)[added].sum() == record["labels_expert_driving"]
    scores = columns[DAGGER_SCORE_KEY].reshape(-1)[added]
    assert np.isfinite(scores).all() and 0 <= scores.min() <= scores.max() <= 1
    # lerobot-train continued the starting checkpoint on the aggregated dataset
    checkpoint = round_dir / "train" / "checkpoints" / "last" / "pretrained_model"
    train_config = json.loads((checkpoint / "train_config.json").read_text())
    assert Path(train_config["dataset"]["root"]) == (round_dir / "dataset").resolve()
    assert train_config["policy"]["type"] == "caril" and train_config["steps"] == 2
    item = dataset[dataset.meta.total_frames - 1]
    assert item["observation.images.front"].shape == (3, 64, 64) and bool(item[DAGGER_ROUND_KEY] == 1)


def test_a_resumed_round_writes_the_same_dataset_as_an_uninterrupted_one(trained, compared, tmp_path):
    output = tmp_path / "resumed"
    args = dagger_args(trained, output, CONFIDENCE)
    killed = run("caril-dagger", *args, env={**os.environ, TEST_INTERRUPT_ENV: f"{CONFIDENCE}:1:labels"}, check=False)
    assert killed.returncode == -9
    round_dir = output / "train" / "confidence_one_minus_max_p" / "round_1"
    assert (round_dir / "labels").is_dir() and not (round_dir / "dataset").exists()
    refused = run("caril-dagger", *args, check=False)
    assert refused.returncode == 2 and "--resume" in refused.stderr
    changed = run("caril-dagger", *args, "--resume", "--labels-per-round", 5, check=False)
    assert changed.returncode == 2 and "other settings" in changed.stderr and "budget" in changed.stderr
    run("caril-dagger", *args, "--resume")
    first = json.loads((output / "results.json").read_text())["timing"]
    run("caril-dagger", *args, "--resume")  # nothing left to do: the results again, the time added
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
    visits = [{"score": s} for s in (0.1, 0.9, 0.3, 0.8, 0.2)]
    assert parse_strategy("dagger").select(visits, 3) == [0, 1, 2]
    assert parse_strategy("bc").select(visits, 10) == [0, 1, 2, 3, 4]
    assert parse_strategy(CONFIDENCE).select(visits, 2) == [1, 3]  # the two least confident, in visit order
    for name, message in (("confidence:ensemble_std", "unknown score"), ("thrifty", "unknown strategy")):
        with pytest.raises(ValueError, match=message):
            parse_strategy(name)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (("--strategies", "dagger,nope"), "unknown strategy 'nope'"),
        (("--rounds", 0), "--rounds must be at least 1"),
        (("--eval-condition", "paper"), "unknown --eval-condition 'paper'"),
        (("--handover-rate", 1.5), "--handover-rate must be in"),
        (("--val-dataset", "/nonexistent"), "--val-dataset: no LeRobot dataset at /nonexistent"),
    ],
)
def test_bad_input_is_refused_before_any_work(trained, tmp_path, extra, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        dagger_cli.main([*map(str, dagger_args(trained, tmp_path / "out", CONFIDENCE)), *map(str, extra)])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_confidence_needs_a_validation_set(trained, tmp_path, capsys):
    args = [str(a) for a in dagger_args(trained, tmp_path / "out", CONFIDENCE)]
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
    assert "McNemar" in text and "![dagger](dagger/dagger.png)" in text
    assert (results_dir / "dagger" / "dagger.png").is_file()
