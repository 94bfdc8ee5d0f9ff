"""The whole pipeline through its real commands: caril-collect -> caril-prepare -> lerobot-train -> caril-eval."""

import json
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from caril_policy.evaluation import cli as eval_cli
from caril_policy.evaluation.rollout import STEP_COLUMNS

BIN = Path(sys.executable).parent
ROOT = Path(__file__).parents[1]
ROUTES = ("straight", "one_turn")
CONDITIONS = ("nominal", "disturbed")


def run(command: str, *args) -> subprocess.CompletedProcess:
    result = subprocess.run([str(BIN / command), *map(str, args)], capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, f"{command} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("pipeline")
    run(
        "caril-collect",
        "--output", work / "raw", "--towns", "town_a,town_b", "--routes", ",".join(ROUTES),
        "--episodes", 2, "--max-steps", 80, "--image-size", 64, "--workers", 2,
    )  # fmt: skip
    run("caril-prepare", "--input", work / "raw", "--output", work / "prepared")
    run(
        "lerobot-train",
        f"--config_path={ROOT / 'configs' / 'train_quickstart.json'}",
        f"--dataset.root={work / 'prepared' / 'train'}",
        f"--output_dir={work / 'train'}",
        "--steps=4", "--save_freq=2", "--batch_size=16", "--log_freq=2",
    )  # fmt: skip
    run(
        "caril-eval",
        "--train-dir", work / "train", "--output", work / "eval", "--routes", ",".join(ROUTES),
        "--conditions", ",".join(CONDITIONS), "--trials", 2, "--n-points", 50,
    )  # fmt: skip
    return work / "eval"


def test_results_have_the_papers_tables_for_every_condition_and_checkpoint(pipeline):
    results = json.loads((pipeline / "results.json").read_text())
    assert set(results["checkpoints"]) == {"step_2", "step_4"}
    assert results["setup"]["final_checkpoint"] == "step_4"
    for block in (results, *results["conditions"].values()):
        for route in ROUTES:
            for mode in ("with_correction", "without_correction"):
                row = block["routes"][route][mode]
                assert row["n_runs"] == 2
                assert {"frechet_mean", "dtw_std", "area_mean", "curve_length_mean", "departure_mean"} <= set(row)
        assert set(block["overall"]) == {"with_correction", "without_correction"}
        assert set(block["paired"]) == {"rescued", "lost", "both_departed", "neither_departed"}
    assert set(results["conditions"]) == set(CONDITIONS)
    assert results["routes"] == results["conditions"]["nominal"]["routes"]
    assert 0.0 <= results["classification"]["accuracy"] <= 1.0
    assert len(results["classification"]["confusion_matrix"]) == 11


def test_every_trial_is_logged_and_summarised(pipeline):
    trials = pd.read_csv(pipeline / "trials.csv")
    assert len(trials) == 2 * len(CONDITIONS) * len(ROUTES) * 2 * 2  # checkpoints x conditions x routes x modes x seeds
    for log in trials["log"]:
        steps = pd.read_csv(pipeline / log)
        assert tuple(steps.columns) == STEP_COLUMNS and len(steps) > 0
        assert steps["case"].between(1, 4).all()
    seeds = trials.groupby("mode")["seed"].apply(sorted)
    assert seeds["with_correction"] == seeds["without_correction"]


def test_report_and_figures(pipeline):
    report = (pipeline / "report.md").read_text()
    for heading in ("Table III", "Tables IV-VI", "Driving in every condition", "What the numbers say"):
        assert heading in report
    figures = pipeline / "figures"
    expected = ["confusion_matrix.png"] + [
        f"{kind}_{c}.png" for c in CONDITIONS for kind in ("trajectories", "confidence")
    ]
    for name in expected:
        assert (figures / name).stat().st_size > 10_000
        assert f"figures/{name}" in report
    assert list(figures.glob("camera_*.gif"))


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--trials", "0"], "--trials must be positive"),
        (["--conditions", "nominal,foggy"], "unknown condition"),
        (["--routes", "three_turn"], "unknown route"),
        ([], "give --train-dir or at least one --checkpoint"),
    ],
)
def test_caril_eval_rejects_bad_input_before_any_work(args, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        eval_cli.main([*args, "--output", str(tmp_path / "eval")])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "eval").exists()


def test_caril_eval_never_overwrites_without_the_flag_nor_anything_but_its_own_output(pipeline, capsys):
    with pytest.raises(SystemExit):
        eval_cli.main(["--train-dir", str(pipeline.parent / "train"), "--output", str(pipeline)])
    assert "pass --overwrite" in capsys.readouterr().err
    assert (pipeline / "results.json").is_file()
    raw = pipeline.parent / "raw"
    with pytest.raises(SystemExit):
        eval_cli.main(["--train-dir", str(pipeline.parent / "train"), "--output", str(raw), "--overwrite"])
    assert "not a caril-eval output" in capsys.readouterr().err
    assert (raw / "meta" / "info.json").is_file()
