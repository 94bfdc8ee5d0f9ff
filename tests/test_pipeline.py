"""The whole pipeline through its real commands: caril-collect -> caril-prepare -> lerobot-train -> caril-eval."""

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from caril_policy import cli_support
from caril_policy.data import prepare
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


# ----------------------------------------------------------------------------------------------
# failures of the system: one sentence naming the path and what to do, nothing half-written


def failing_args(command: str, work: Path, out: Path) -> list:
    """Arguments that make ``command`` write to ``out``."""
    return {
        "caril-collect": [
            "--output", out, "--towns", "town_a", "--routes", "straight", "--episodes", 1, "--max-steps", 12,
            "--image-size", 32, "--steering-range", 30, "--workers", 1,
        ],
        "caril-prepare": ["--input", work / "raw", "--output", out],
        "caril-eval": [
            "--train-dir", work / "train", "--output", out, "--routes", "straight", "--conditions", "nominal",
            "--trials", 1, "--n-points", 50,
        ],
        "caril-hub": ["card", "--root", work / "raw", "--output", out],
    }[command]  # fmt: skip


@pytest.fixture
def mount_tmpfs(tmp_path):
    """``mount_tmpfs(name, options)``: a fresh tmpfs at ``tmp_path / name``, unmounted afterwards (needs root)."""
    mounted = []

    def mount(name: str, options: str) -> Path:
        path = tmp_path / name
        path.mkdir()
        if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)]).returncode:
            pytest.skip("mounting a tmpfs needs root")
        mounted.append(path)
        return path

    yield mount
    for path in mounted:
        subprocess.run(["umount", str(path)], check=True)


def output_that_fails(kind: str, command: str, tmp_path: Path, mount_tmpfs) -> tuple[Path, str]:
    """An output path that fails the way ``kind`` says, and the hint the message must give."""
    if kind == "read_only":
        if os.geteuid() != 0:  # root writes through permission bits, so root gets a read-only file system
            (tmp_path / "locked").mkdir(mode=0o555)
            return tmp_path / "locked" / "out", "permission denied for"
        return mount_tmpfs("read_only", "ro,size=1m") / "out", "is on a read-only file system"
    if kind == "full_disk":
        disk = mount_tmpfs("full", "size=64k")
        free = 12 if command == "caril-collect" else 4  # KiB: enough for caril-collect to fail writing frames
        (disk / "filler").write_bytes(b"\0" * (64 - free) * 1024)
        return disk / "out", "no space left on the disk of"
    (tmp_path / "a_file").write_text("not a directory")
    return tmp_path / "a_file" / "out", "part of this path is a regular file, not a directory"


@pytest.mark.parametrize("kind", ["read_only", "full_disk", "through_a_file"])
@pytest.mark.parametrize("command", ["caril-collect", "caril-prepare", "caril-eval", "caril-hub"])
def test_system_failures_end_in_one_sentence_and_leave_no_output(
    command, kind, pipeline, tmp_path, mount_tmpfs, monkeypatch, capsys, caplog
):
    out, hint = output_that_fails(kind, command, tmp_path, mount_tmpfs)
    monkeypatch.setattr(sys, "argv", [command, *map(str, failing_args(command, pipeline.parent, out))])
    script = getattr(cli_support, command.replace("-", "_"))  # what the console script runs
    assert script() == 1
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"{command}: ") and hint in last, err[-2000:]
    assert str(out.parent) in last and last.endswith("(set CARIL_DEBUG=1 to see the traceback)")
    assert "Traceback" not in err
    assert len([r for r in caplog.records if "Error writing image" in r.getMessage()]) <= 1  # not one per frame
    assert not out.exists()  # nothing half-written where the output belongs


def test_caril_debug_shows_the_traceback(pipeline, tmp_path, monkeypatch):
    (tmp_path / "a_file").write_text("not a directory")
    monkeypatch.setenv(cli_support.DEBUG_ENV, "1")
    argv = failing_args("caril-prepare", pipeline.parent, tmp_path / "a_file" / "out")
    with pytest.raises(NotADirectoryError):
        cli_support.run_command("caril-prepare", prepare.main, list(map(str, argv)))


def test_a_failed_write_without_a_file_name_names_the_output():
    error = OSError(errno.ENOSPC, "No space left on device")  # what a full disk raises from write()
    wrapped = RuntimeError("An error occurred while generating the dataset")
    wrapped.__cause__ = error
    described = cli_support.describe_failure(wrapped, ["--input", "in", "--output=data/x"], ("--output",))
    assert described == "no space left on the disk of data/x: free some space there or write elsewhere"
    assert cli_support.describe_failure(ValueError("a bug"), [], ("--output",)) is None  # keeps its traceback


def test_a_missing_checkpoint_is_named_by_the_caril_eval_console_script(tmp_path):
    missing = tmp_path / "outputs" / "train" / "checkpoints" / "last" / "pretrained_model"
    result = subprocess.run(
        [str(BIN / "caril-eval"), "--checkpoint", str(missing), "--output", str(tmp_path / "eval")],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode == 1
    assert f"caril-eval: checkpoint {missing} does not exist" in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "eval").exists()


def test_a_broken_caril_json_is_named(pipeline, tmp_path, monkeypatch, capsys):
    work = pipeline.parent
    broken = tmp_path / "train_split"
    shutil.copytree(work / "prepared" / "train", broken)
    caril_json = broken / "meta" / "caril.json"
    caril_json.write_text(caril_json.read_text()[:200])
    with pytest.raises(SystemExit) as exit_info:
        prepare.main(["--input", str(broken), "--output", str(tmp_path / "prepared")])
    assert exit_info.value.code == 2
    assert f"--input: {caril_json} is not valid JSON" in capsys.readouterr().err
    checkpoint = tmp_path / "checkpoint"  # trained on the broken copy
    shutil.copytree(work / "train" / "checkpoints" / "last" / "pretrained_model", checkpoint)
    train_config = json.loads((checkpoint / "train_config.json").read_text())
    train_config["dataset"]["root"] = str(broken)
    (checkpoint / "train_config.json").write_text(json.dumps(train_config))
    argv = ["--checkpoint", str(checkpoint), "--test-dataset", str(work / "prepared" / "test")]
    monkeypatch.setattr(sys, "argv", ["caril-eval", *argv, "--output", str(tmp_path / "eval")])
    assert cli_support.caril_eval() == 1
    assert f"caril-eval: {caril_json} is not valid JSON" in capsys.readouterr().err
    assert not (tmp_path / "eval").exists()
