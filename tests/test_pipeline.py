"""The whole pipeline through its real commands: caril-collect -> caril-prepare -> lerobot-train (two
training runs) -> caril-eval, and what its results, report and figures hold."""

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from caril_policy import cli_support
from caril_policy.data.prepare import cli as prepare
from caril_policy.evaluation import cli as eval_cli
from caril_policy.evaluation.closed_loop.arms import ARMS, ArmSpec
from caril_policy.evaluation.closed_loop.conditions import AXES, Axis
from caril_policy.evaluation.closed_loop.rollout import STEP_COLUMNS
from caril_policy.evaluation.plan import build_plan
from caril_policy.evaluation.reporting import readme as readme_cli
from caril_policy.evaluation.reporting.cells import number

BIN = Path(sys.executable).parent
ROOT = Path(__file__).parents[1]
CONDITIONS = ("nominal", "curvature:1", "paper")
ARM_NAMES = (
    "caril",
    "caril_expected",
    "regression",
    "caril_calibrated",
    "classification_only",
    "mc_dropout",
    "ensemble",
    "expert",
)
SHARED = ("ensemble", "expert")  # driven once for both runs
EVAL_ARGS = ("--conditions", ",".join(CONDITIONS), "--scenarios", 3, "--trials", 1, "--n-points", 50, "--mc-passes", 4)


def run(command: str, *args) -> subprocess.CompletedProcess:
    result = subprocess.run([str(BIN / command), *map(str, args)], capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, f"{command} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("pipeline")
    run(
        "caril-collect", "--output", work / "raw", "--scenarios", "train", "--episodes", 6, "--max-steps", 80,
        "--image-size", 64, "--workers", 2,
    )  # fmt: skip
    run(
        "caril-collect", "--output", work / "shifted", "--scenarios", "held_out", "--episodes", 2, "--max-steps", 40,
        "--image-size", 64, "--workers", 1, "--steering-range", 30,
    )  # fmt: skip
    run(
        "caril-prepare",
        "--input",
        work / "raw",
        "--output",
        work / "prepared",
        "--train-towns",
        "",
        "--split-towns",
        "train",
    )
    for seed in (1, 2):
        run(
            "lerobot-train",
            f"--config_path={ROOT / 'configs' / 'train_quickstart.json'}",
            f"--dataset.root={work / 'prepared' / 'train'}",
            f"--output_dir={work / 'train' / f'seed_{seed}'}",
            f"--seed={seed}", "--steps=4", "--save_freq=2", "--batch_size=16", "--log_freq=2",
        )  # fmt: skip
    run("caril-eval", *eval_args(work, work / "eval"), "--checkpoints", "first,last")
    return work / "eval"


def eval_args(work: Path, output: Path) -> list[str]:
    """caril-eval's arguments for the pipeline's two runs, every arm, a validation and a shifted set."""
    runs = [str(arg) for seed in (1, 2) for arg in ("--train-dir", work / "train" / f"seed_{seed}")]
    sets = ["--val-dataset", str(work / "raw"), "--offline-set", f"held_out={work / 'shifted'}"]
    handover = [
        "--handover-scores",
        "entropy,ensemble_std",
        "--handover-rates",
        "0.2",
        "--handover-conditions",
        "nominal",
    ]
    arms = ["--arms", ",".join(ARM_NAMES), *handover]
    return [*runs, *sets, *arms, "--output", str(output), *map(str, EVAL_ARGS)]


def train_dirs(pipeline: Path) -> list[str]:
    return [str(arg) for seed in (1, 2) for arg in ("--train-dir", pipeline.parent / "train" / f"seed_{seed}")]


def test_results_hold_every_arm_with_intervals_paired_tests_and_the_old_keys(pipeline):
    results = json.loads((pipeline / "results.json").read_text())
    assert list(results["arms"])[: len(ARM_NAMES)] == list(ARM_NAMES) and results["n_training_runs"] == 2
    assert set(results["checkpoints"]) == {"step_2", "step_4"} and results["setup"]["final_checkpoint"] == "step_4"
    assert list(results["conditions"]) == list(CONDITIONS)
    for condition in results["conditions"].values():
        assert condition["n_scenarios"] == 3 and condition["n_training_runs"] == 2
        for arm in ARM_NAMES:
            stats = condition["arms"][arm]
            shared = arm in SHARED
            assert stats["n_trials"] == (3 if shared else 6) and 0.0 <= stats["departure_rate"] <= 1.0
            low, high = stats["ci95"]
            assert low <= stats["departure_rate"] <= high
            for metric in ("frechet", "dtw", "area", "curve_length", "completion"):
                assert {"mean", "ci95"} <= set(stats[metric])
            assert set(condition["runs"]) == {"seed_1", "seed_2", "all_runs"}  # all_runs: the shared ensemble
        pair = condition["paired"]["caril__vs__regression"]
        assert {"rescued", "lost", "mcnemar_p", "frechet_difference"} <= set(pair) and pair["n_pairs"] == 6
        assert set(condition["paired"]) >= {"caril__vs__caril_expected", "caril_expected__vs__regression"}
        ensemble_pair = condition["paired"]["caril__vs__ensemble"]
        assert ensemble_pair["unit"] == "scenario" and ensemble_pair["n_pairs"] == 3
        # the first versions' keys, as aliases of the CARIL pair
        assert condition["overall"]["with_correction"] == condition["overall"]["caril"]
        assert condition["overall"]["without_correction"] == condition["overall"]["regression"]
        assert condition["paired"]["rescued"] == pair["rescued"] and condition["paired"]["lost"] == pair["lost"]
        assert {"with_correction", "without_correction"} <= set(next(iter(condition["routes"].values())))
    assert results["routes"] == results["conditions"]["paper"]["routes"]
    assert set(results["routes"]) == {"straight", "one_turn", "two_turn"}
    assert 0.0 <= results["classification"]["accuracy"] <= 1.0
    assert len(results["classification"]["confusion_matrix"]) == 11
    assert len(results["classification_spread"]["accuracy"]["runs"]) == 2


def test_results_hold_uncertainty_quality_calibration_and_failure_prediction(pipeline):
    results = json.loads((pipeline / "results.json").read_text())
    assert set(results["uncertainty"]) == set(results["calibration"]) == {"test", "held_out"}
    for split, scores in results["uncertainty"].items():
        assert set(scores) == {"one_minus_max_p", "entropy", "disagreement", "mc_std", "ensemble_std"}, split
        for entry in scores.values():
            assert {"auroc", "auprc", "aurc", "risk_coverage"} <= set(entry)
            assert entry["auroc"] is None or 0.0 <= entry["auroc"] <= 1.0
        calibration = results["calibration"][split]
        assert {"ece", "ece_temperature", "nll", "nll_temperature", "brier", "temperature"} <= set(calibration)
        assert calibration["temperature"] > 0
    prediction = results["failure_prediction"]
    assert set(prediction) == set(CONDITIONS)
    assert "ensemble_std" in prediction["paper"]["ensemble"] and "mc_std" in prediction["paper"]["regression"]
    for scores in prediction["paper"].values():
        for entry in scores.values():
            assert {"auroc_k10", "auroc_k20", "median_lead_s", "departures", "flagged"} <= set(entry)
    report = (pipeline / "report.md").read_text()
    assert "Is the confidence any good?" in report and "the best error detector is" in report


def test_results_hold_the_hand_over_curve(pipeline, tmp_path):
    results = json.loads((pipeline / "results.json").read_text())
    assert results["setup"]["handover_condition"] == "nominal"
    assert set(results["handover"]) == {"entropy", "ensemble_std", "random"}
    for score, by_rate in results["handover"].items():
        entry = by_rate["0.2"]
        assert {"interventions_per_km", "expert_share", "departure_rate", "ci95"} <= set(entry), score
        assert 0.0 <= entry["expert_share"]["mean"] <= 1.0
    assert results["handover"]["ensemble_std"]["0.2"]["n_trials"] == 3  # shared by the runs: driven once
    for score, base in (("entropy", "regression"), ("ensemble_std", "ensemble"), ("random", "regression")):
        summary = results["handover"][score]["summary"]  # the area under the curve, anchored at both ends
        assert 0.0 <= summary["area"] <= 1.0 and summary["policy_alone"]["arm"] == base, score
        assert summary["expert_alone"]["arm"] == "expert" and len(summary["run_areas"]) == (
            1 if base == "ensemble" else 2
        )
    assert results["handover"]["entropy"]["summary"]["ci95"] is not None  # over the two runs
    assert results["handover"]["ensemble_std"]["summary"]["ci95"] is None  # one ensemble: no interval over runs
    assert "handover:entropy:0.2" not in results["conditions"]["paper"]["arms"]  # only where asked
    paired = results["conditions"]["nominal"]["paired"]
    assert (
        "handover:entropy:0.2__vs__handover:random:0.2" in paired and "regression__vs__handover:entropy:0.2" in paired
    )
    assert not any(key.startswith("caril__vs__handover") for key in paired)
    # the curve's ends missing from --arms drive in the hand-over conditions only
    args = [*train_dirs(pipeline), "--arms", "caril", "--handover-scores", "ensemble_std"]
    args += ["--val-dataset", str(pipeline.parent / "raw")]
    plan = build_plan(**vars(eval_cli.build_parser().parse_args([*args, "--output", str(tmp_path / "eval")])))
    anchors = ("ensemble", "regression", "expert")  # ensemble_std's policy alone, random's, the expert
    assert plan.protocol.arms[:4] == ("caril", *anchors) and len(plan.protocol.arms) == 4 + 2 * 8  # 8 rates
    assert plan.protocol.arm_conditions["expert"] == ("held_out",) and "caril" not in plan.protocol.arm_conditions
    report = (pipeline / "report.md").read_text()
    assert "Hand-over to the expert" in report and "figures/handover.png" in report
    assert "the smallest area under departures against expert share" in report
    assert f"| entropy | {number(results['handover']['entropy']['summary']['area'])} [" in report  # area [ci95]


def test_results_hold_each_axis_level_its_summary_and_the_primary_tests(pipeline):
    results = json.loads((pipeline / "results.json").read_text())
    axis = results["axes"]["curvature"]
    assert list(axis["levels"]) == ["0", "1"] and axis["summary_levels"] == ["curvature:1"]
    assert [level["condition"] for level in axis["levels"].values()] == ["nominal", "curvature:1"]
    for level in axis["levels"].values():
        assert level["drivable"] is True  # the expert drove it without a departure
        for arm in ARM_NAMES:
            entry = level["arms"][arm]
            assert entry["ci95"][0] <= entry["departure_rate"] <= entry["ci95"][1]
    for arm in ARM_NAMES:
        summary = axis["summary"][arm]
        assert summary["mean_departure_rate"] == results["conditions"]["curvature:1"]["arms"][arm]["departure_rate"]
        assert summary["ci95"][0] <= summary["mean_departure_rate"] <= summary["ci95"][1]
    for pair in ("caril__vs__regression", "caril__vs__classification_only"):
        test = results["primary"][pair]["curvature"]
        assert {"difference", "ci95", "p_value", "p_adjusted", "family"} <= set(test) and test["family"] == "primary"
        assert set(results["primary"][pair]) == {"curvature", "nominal", "paper"}  # nominal: not an axis level
    report = (pipeline / "report.md").read_text()
    assert "## Shift axes" in report and "### curvature: turn radii scaled" in report


def test_every_trial_is_logged_and_arms_drive_the_same_scenarios(pipeline):
    trials = pd.read_csv(pipeline / "trials.csv")
    # per checkpoint (2): 6 arms x 2 runs x 3 conditions x 3 scenarios, the shared ensemble and expert once,
    # and in nominal only the hand-over arms (entropy and random per run, ensemble_std shared)
    assert len(trials) == 2 * (6 * 2 * 9 + 2 * 9 + (2 * 2 + 1) * 3)
    for log, arm in zip(trials["log"], trials["arm"], strict=True):
        steps = pd.read_csv(pipeline / log)
        assert tuple(steps.columns) == STEP_COLUMNS and len(steps) > 0
        assert steps["expert_steering"].between(-1, 1).all()
        if arm == "expert":  # the expert's own action is the label: no error, no CARIL diagnostics
            assert np.allclose(steps["action_error"], 0, atol=1e-6) and steps["case"].isna().all()
            continue
        assert steps["case"].between(1, 4).all()
        assert np.allclose(steps["regression_error"], steps["regression"] - steps["expert_steering"])
        assert np.allclose(steps["class_error"], steps["class_expectation"] - steps["expert_steering"])
    for _, condition in trials.groupby("condition"):
        scenarios = condition.groupby("arm")["scenario"].apply(lambda s: sorted(set(s)))
        assert all(s == scenarios["caril"] for s in scenarios)
    assert (trials.groupby(["scenario", "run", "checkpoint"])["seed"].nunique() == 1).all()


def test_report_and_figures(pipeline):
    report = (pipeline / "report.md").read_text()
    for heading in ("Departures per condition", "Paired comparisons", "Per training run", "Table III",
                    "Tables IV-VI", "Scenarios"):  # fmt: skip
        assert heading in report
    figures = pipeline / "figures"
    expected = ["confusion_matrix.png", "departures.png", "scenarios.png", "reliability.png", "risk_coverage.png"]
    stems = [c.replace(":", "_") for c in CONDITIONS]
    expected += ["auroc.png", "axis_curvature.png"]
    expected += [f"{kind}_{c}.png" for c in stems for kind in ("trajectories", "confidence")]
    for name in expected:
        assert (figures / name).stat().st_size > 10_000
        assert f"figures/{name}" in report
    assert len(list(figures.glob("camera_*.gif"))) == len(CONDITIONS)


def test_the_report_starts_with_its_answer(pipeline):
    """The first screen names the primary comparison and its verdict, and the rule behind "significant"."""
    results = json.loads((pipeline / "results.json").read_text())
    head = "\n".join((pipeline / "report.md").read_text().splitlines()[:15])
    assert "**caril vs regression** (primary)." in head and "*Significant* means" in head
    assert "Departure rates, " in head
    pair = results["conditions"]["paper"]["paired"]["caril__vs__regression"]  # paper: no axis level
    assert pair["family"] == "primary" and 0 <= pair["p_value"] <= pair["p_adjusted"] <= 1
    assert pair["p_value"] == (pair["run_p"] if pair["run_p"] is not None else pair["mcnemar_p"])
    assert set(pair["departure_difference"]) == {"mean", "ci95"}
    assert results["primary"]["caril__vs__regression"]["paper"]["p_adjusted"] == pair["p_adjusted"]
    assert results["conditions"]["paper"]["paired"]["caril__vs__caril_expected"]["family"] == "secondary"
    # at an axis level the primary pair is secondary: the axis' summary is the primary test
    assert results["conditions"]["curvature:1"]["paired"]["caril__vs__regression"]["family"] == "secondary"


def test_readme_and_results_pages_are_generated_from_a_run(pipeline, tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("intro\n<!-- results:headline:begin -->\nold numbers\n<!-- results:headline:end -->\nrest\n")
    (pipeline.parent / "timing.json").write_text('{"install": 200, "collect": 30, "prepare": 20, "train": 400, '
                                                 '"evaluate": 300, "total": 750}')  # fmt: skip
    readme_cli.main(["--readme", str(readme), "--run", f"demo={pipeline.parent}"])
    text = readme.read_text()
    assert text.startswith("intro\n") and text.endswith("rest\n") and "old numbers" not in text
    assert "| nominal | " in text and "**caril vs regression** (primary)." in text and "12.5 min" in text
    link = "docs/results/demo/departures.png"
    assert link in text and (tmp_path / link).stat().st_size > 10_000
    page = (tmp_path / "docs" / "results" / "demo.md").read_text()
    assert "## Paired comparisons" in page and "(demo/trajectories_nominal.png)" in page
    assert (tmp_path / "docs" / "results" / "demo" / "results.json").read_bytes() == (
        pipeline / "results.json"
    ).read_bytes()
    readme.write_text("no markers\n")
    with pytest.raises(SystemExit, match="no <!-- results:headline:begin -->"):
        readme_cli.main(["--readme", str(readme)])


class SteerLeft:
    """A new arm for the test: always steers hard left."""

    def begin(self, stream_seeds):
        pass

    def act(self, observation, rows, expert):
        batch = len(next(iter(observation.values())))
        diagnostics = {key: np.full(batch, np.nan) for key in ("regression", "confidence", "entropy", "corrected")}
        diagnostics |= {key: np.zeros(batch, dtype=int) for key in ("case", "class_bin", "regression_bin")}
        return np.full((batch, 1), -1.0, dtype=np.float32), diagnostics | {"policy_action": np.full(batch, -1.0)}


def test_a_new_arm_is_one_entry_in_the_arm_table(pipeline, tmp_path, monkeypatch):
    monkeypatch.setitem(ARMS, "steer_left", ArmSpec("steer_left", "always full left", lambda loaded: SteerLeft()))
    output = tmp_path / "eval"
    eval_cli.main(
        [*train_dirs(pipeline), "--output", str(output), "--arms", "steer_left,regression", *map(str, EVAL_ARGS)]
    )
    results = json.loads((output / "results.json").read_text())
    assert list(results["arms"]) == ["steer_left", "regression"]
    for condition in results["conditions"].values():
        assert condition["arms"]["steer_left"]["departure_rate"] == 1.0  # full left always leaves the lane
        assert "steer_left__vs__regression" in condition["paired"]
    assert "steer_left" in (output / "report.md").read_text()


def test_a_new_axis_is_one_entry_in_the_axis_table(pipeline, tmp_path, monkeypatch):
    monkeypatch.setitem(
        AXES, "spawn", Axis("spawn", "spawn offset wider", (("up to 1 m", {"initial_offset": 1.0}, {}),))
    )
    output = tmp_path / "eval"
    args = ["--arms", "regression,expert", "--conditions", "spawn", "--scenarios", "2", "--n-points", "50"]
    assert eval_cli.main([*train_dirs(pipeline), "--output", str(output), *args]) == 0
    results = json.loads((output / "results.json").read_text())
    assert list(results["conditions"]) == ["nominal", "spawn:1"]
    axis = results["axes"]["spawn"]
    assert axis["factor"] == "spawn offset wider" and list(axis["levels"]) == ["0", "1"]
    assert set(axis["summary"]) == {"regression", "expert"}
    report = (output / "report.md").read_text()
    assert "### spawn: spawn offset wider" in report and "figures/axis_spawn.png" in report
    assert (output / "figures" / "axis_spawn.png").stat().st_size > 10_000


def test_without_the_paper_condition_no_paper_tables_are_claimed(pipeline, tmp_path):
    """Tables IV-VI (and the top-level routes / overall / paired keys) are the paper's routes' only."""
    output = tmp_path / "eval"
    args = ["--arms", "regression", "--conditions", "nominal", "--scenarios", "1", "--n-points", "50"]
    assert eval_cli.main([*train_dirs(pipeline), "--output", str(output), *args]) == 0
    results = json.loads((output / "results.json").read_text())
    assert not {"routes", "overall", "paired"} & set(results) and results["setup"]["headline_condition"] is None
    assert set(results["conditions"]) == {"nominal"}
    report = (output / "report.md").read_text()
    assert "Not evaluated: the paper's tables are of its three routes" in report
    assert "condition `nominal` (paper Tables IV-VI)" not in report


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--trials", "0"], "--trials must be at least 1"),
        (["--scenarios", "0"], "--scenarios must be at least 1"),
        (["--workers", "0"], "--workers must be at least 1"),
        (["--conditions", "nominal,foggy"], "unknown condition"),
        (["--arms", "caril,oracle"], "unknown arm"),
        (["--arms", "caril,caril"], "named twice"),
        (["--town", "town_z"], "unknown town"),
        ([], "give at least one --train-dir or --checkpoint"),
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
        eval_cli.main([*train_dirs(pipeline), "--output", str(pipeline)])
    assert "pass --overwrite" in capsys.readouterr().err
    assert (pipeline / "results.json").is_file()
    raw = pipeline.parent / "raw"
    with pytest.raises(SystemExit):
        eval_cli.main([*train_dirs(pipeline), "--output", str(raw), "--overwrite"])
    assert "not a caril-eval output" in capsys.readouterr().err
    assert (raw / "meta" / "info.json").is_file()


@pytest.mark.parametrize(
    ("arms", "runs", "message"),
    [
        ("ensemble", 1, "needs at least two training runs"),
        ("caril_calibrated", 2, "needs --val-dataset"),
        ("regression_only", 2, "needs --regression-only-dir"),
    ],
)
def test_arms_name_what_they_need(pipeline, tmp_path, capsys, arms, runs, message):
    with pytest.raises(SystemExit) as exit_info:
        eval_cli.main([*train_dirs(pipeline)[: 2 * runs], "--arms", arms, "--output", str(tmp_path / "eval")])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------
# failures of the system: one sentence naming the path and what to do, nothing half-written


def failing_args(command: str, work: Path, out: Path) -> list:
    """Arguments that make ``command`` write to ``out``."""
    return {
        "caril-collect": [
            "--output", out, "--towns", "town_a", "--routes", "straight", "--episodes", 1, "--max-steps", 12,
            "--image-size", 32, "--steering-range", 30, "--workers", 1,
        ],
        "caril-prepare": ["--input", work / "raw", "--output", out, "--train-towns", "", "--split-towns", "train"],
        "caril-eval": [
            "--train-dir", work / "train" / "seed_1", "--output", out, "--arms", "regression", "--conditions",
            "nominal", "--scenarios", 1, "--n-points", 50,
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


def test_a_broken_caril_json_is_named(pipeline, tmp_path, capsys):
    work = pipeline.parent
    broken = tmp_path / "train_split"
    shutil.copytree(work / "prepared" / "train", broken)
    caril_json = broken / "meta" / "caril.json"
    caril_json.write_text(caril_json.read_text()[:200])
    with pytest.raises(SystemExit) as exit_info:
        prepare.main(["--input", str(broken), "--output", str(tmp_path / "prepared")])
    assert exit_info.value.code == 2
    assert f"--input: {caril_json} is not valid JSON" in capsys.readouterr().err
    assert not (tmp_path / "prepared").exists()
