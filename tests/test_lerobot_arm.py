"""LeRobot's own ACT on CARIL's data: ``lerobot-train --policy.type=act`` with configs/train_act.json on a prepared
dataset, its checkpoint as a caril-eval arm (``--policy act=TRAIN_DIR``), and what ``--policy`` refuses."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.utils.constants import ACTION

from caril_policy.evaluation import cli as eval_cli
from caril_policy.evaluation.closed_loop.arms import DIAGNOSTICS
from caril_policy.evaluation.closed_loop.lerobot_arm import LerobotArm, load_lerobot_policy
from caril_policy.lerobot_patches import install_act_for_driving_datasets
from caril_policy.sim.world import World

BIN = Path(sys.executable).parent
ROOT = Path(__file__).parents[1]
FRONT = "observation.images.front"
EVAL_ARGS = ("--conditions", "nominal", "--scenarios", "2", "--n-points", "50", "--mc-passes", "2")


def run(command: str, *args) -> subprocess.CompletedProcess:
    result = subprocess.run([str(BIN / command), *map(str, args)], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, f"{command} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    """A tiny prepared CARIL dataset, one CARIL run (4 steps) and one ACT run (2 steps) on it."""
    work = tmp_path_factory.mktemp("act")
    run(
        "caril-collect", "--output", work / "raw", "--scenarios", "train", "--episodes", 3, "--max-steps", 40,
        "--workers", 1,
    )  # fmt: skip
    run("caril-prepare", "--input", work / "raw", "--output", work / "prepared", "--train-towns", "",
        "--split-towns", "train")  # fmt: skip
    train = (f"--dataset.root={work / 'prepared' / 'train'}", "--batch_size=4", "--log_freq=1", "--num_workers=0")
    run("lerobot-train", f"--config_path={ROOT / 'configs' / 'train_quickstart.json'}", *train,
        f"--output_dir={work / 'caril'}", "--steps=2", "--save_freq=2")  # fmt: skip
    act = run("lerobot-train", f"--config_path={ROOT / 'configs' / 'train_act.json'}", *train,
              f"--output_dir={work / 'act'}", "--steps=2", "--save_freq=2")  # fmt: skip
    (work / "act_train.log").write_text(act.stdout + act.stderr)
    return work


def test_lerobot_train_trains_act_on_a_prepared_caril_dataset_with_the_preset(work):
    checkpoint = work / "act" / "checkpoints" / "000002" / "pretrained_model"
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["type"] == "act" and (config["chunk_size"], config["n_action_steps"]) == (10, 1)
    assert set(config["input_features"]) == {FRONT} and config["output_features"]["action"]["shape"] == [1]
    losses = [float(line.split("l1_loss:")[1].split()[0]) for line in (work / "act_train.log").read_text().splitlines()
              if "l1_loss:" in line]  # fmt: skip
    assert len(losses) == 2 and all(np.isfinite(losses))


def test_act_gets_its_1d_action_chunk_and_runs_without_a_state(work):
    """What the two patches change: LeRobot yields a (1,)-action chunk as (B, chunk), which ACT's own forward
    cannot take; patched, the loss is that of the (B, chunk, 1) chunk, and inference needs no observation.state."""
    install_act_for_driving_datasets()
    policy = ACTPolicy.from_pretrained(work / "act" / "checkpoints" / "last" / "pretrained_model")
    dataset = LeRobotDataset(
        "local/x", root=work / "prepared" / "train", delta_timestamps={ACTION: [i / 10 for i in range(10)]}
    )
    items = [dataset[i] for i in range(3)]
    batch = {key: torch.stack([item[key] for item in items]) for key in (FRONT, ACTION, "action_is_pad")}
    assert batch[ACTION].shape == (3, 10)  # LeRobot's scalar column
    policy.train()
    with pytest.raises(RuntimeError, match="mat1 and mat2 shapes cannot be multiplied"):
        ACTPolicy.forward.__wrapped__(policy, batch)
    torch.manual_seed(0)
    loss, _ = policy.forward(batch)
    torch.manual_seed(0)
    expected, _ = policy.forward({**batch, ACTION: batch[ACTION].unsqueeze(-1)})
    assert torch.isfinite(loss) and torch.equal(loss, expected)
    policy.reset()
    assert policy.select_action({FRONT: batch[FRONT]}).shape == (3, 1)


def test_the_arm_keeps_one_action_queue_per_trial_as_select_action_does(work):
    """Three trials; the second ends after 3 steps: each trial's actions are those of select_action driving it
    alone (the same refills every n_action_steps, 5 here), whatever rows the others take."""
    loaded = load_lerobot_policy(str(work / "act" / "checkpoints" / "last" / "pretrained_model"), World())
    loaded.policy.config.n_action_steps = 5  # the preset's 1 would make every step a refill
    images = torch.rand(8, 3, 3, 64, 64, generator=torch.Generator().manual_seed(0))  # step x trial x image
    arm = LerobotArm(loaded, DIAGNOSTICS)
    arm.begin([0, 1, 2])
    got = {trial: [] for trial in range(3)}
    for step in range(8):
        rows = [0, 1, 2] if step < 3 else [0, 2]
        action, diagnostics = arm.act({FRONT: images[step, rows]}, rows, np.zeros(len(rows)))
        for position, row in enumerate(rows):
            got[row].append(action[position, 0])
        assert np.isnan(diagnostics["confidence"]).all() and np.isnan(diagnostics["case"]).all()
    for trial in range(3):
        loaded.policy.reset()
        alone = [
            loaded.postprocessor(loaded.policy.select_action(loaded.preprocessor({FRONT: images[step, [trial]]})))
            for step in range(len(got[trial]))
        ]
        np.testing.assert_allclose(got[trial], [a[0, 0].item() for a in alone], atol=1e-5)
    assert len(set(np.round(got[0], 6))) > 1  # the queue refills: not one action throughout


def test_an_act_checkpoint_drives_as_an_arm_in_caril_eval(work):
    output = work / "eval"
    args = ["--train-dir", str(work / "caril"), "--policy", f"act={work / 'act'}", "--arms", "caril,regression"]
    assert eval_cli.main([*args, "--output", str(output), "--workers", "2", *EVAL_ARGS]) == 0  # spawned workers
    results = json.loads((output / "results.json").read_text())
    assert list(results["arms"]) == ["caril", "regression", "act"]
    nominal = results["conditions"]["nominal"]
    assert 0.0 <= nominal["arms"]["act"]["departure_rate"] <= 1.0 and nominal["arms"]["act"]["n_trials"] == 2
    assert "caril__vs__act" in nominal["paired"]
    logs = sorted((output / "trials").glob("*/*/nominal/act/*.csv"))
    assert len(logs) == 2
    log = pd.read_csv(logs[0])
    assert log["confidence"].isna().all() and log["case"].isna().all() and log["policy_action"].notna().all()
    trials = pd.read_csv(output / "trials.csv")
    assert trials.loc[trials["arm"] == "act", "case1_share"].isna().all()
    assert trials.loc[trials["arm"] == "caril", "case1_share"].notna().all()


@pytest.mark.parametrize(
    ("policy", "message"),
    [
        (["act"], "--policy wants NAME=TRAIN_DIR"),
        (["Act=x"], "--policy wants NAME=TRAIN_DIR"),
        (["caril={act}"], "'caril' is already an arm of caril-eval"),
        (["act={act}", "act={act}"], "give one --policy act=TRAIN_DIR per training run (1"),
        (["act={work}"], "no checkpoints under"),
        (["act={raw}"], "--policy act={raw}: no checkpoints under"),
        (["act={broken}"], "--policy act={broken}: not a LeRobot policy checkpoint ("),
    ],
)
def test_a_bad_policy_value_is_refused_in_one_line_before_any_work(work, tmp_path, policy, message, capsys):
    broken = tmp_path / "broken"
    (broken / "checkpoints" / "000001" / "pretrained_model").mkdir(parents=True)
    (broken / "checkpoints" / "000001" / "pretrained_model" / "config.json").write_text(
        '{"type": "act", "chunk_size": "x"}'
    )
    paths = {"act": work / "act", "work": work, "raw": work / "raw", "broken": broken}
    flags = [arg for item in policy for arg in ("--policy", item.format(**paths))]
    message = message.format(**paths)
    output = tmp_path / "refused"
    with pytest.raises(SystemExit) as exit_info:
        eval_cli.main(["--train-dir", str(work / "caril"), *flags, "--output", str(output), *EVAL_ARGS])
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert exit_info.value.code == 2 and message in error, error
    assert not output.exists()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"input_features": {"observation.state": {"type": "STATE", "shape": [2]}}}, "reads 'observation.state'"),
        ({"input_features": {FRONT: {"type": "VISUAL", "shape": [3, 32, 32]}}}, "sees (32, 32) images"),
        ({"temporal_ensemble_coeff": 0.01, "n_action_steps": 1}, "act on the current frame alone"),
    ],
)
def test_a_policy_the_driving_world_cannot_drive_is_refused(work, tmp_path, change, message, capsys):
    checkpoint = tmp_path / "act" / "checkpoints" / "000002"
    shutil.copytree(work / "act" / "checkpoints" / "000002", checkpoint)
    config_file = checkpoint / "pretrained_model" / "config.json"
    config = json.loads(config_file.read_text())
    config["input_features"] |= change.pop("input_features", {})
    config_file.write_text(json.dumps(config | change))
    flags = ["--train-dir", str(work / "caril"), "--policy", f"act={tmp_path / 'act'}"]
    with pytest.raises(SystemExit) as exit_info:
        eval_cli.main([*flags, "--output", str(tmp_path / "eval"), *EVAL_ARGS])
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert exit_info.value.code == 2 and message in error, error
