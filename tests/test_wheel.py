"""The package as a user gets it: a wheel built from the sources and installed (not editable) in a fresh venv.

The venv gets this project only from the wheel; its dependencies (torch, LeRobot, ...) are the test
environment's own, linked in without this project's editable install, so nothing is downloaded.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).parents[1]
SOURCES = ("caril_policy", "lerobot_policy_caril", "pyproject.toml", "README.md")
OURS = (
    "caril_policy",
    "lerobot_policy_caril",
    "__editable__.lerobot_policy_caril",
    "__editable___lerobot_policy_caril",
)
SCRIPTS = list(tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"])


def run(*command, cwd: Path | str = "/", **kwargs) -> subprocess.CompletedProcess:
    """Run a command outside the checkout (``python -c`` would import the sources from the cwd)."""
    result = subprocess.run([str(c) for c in command], capture_output=True, text=True, timeout=600, cwd=cwd, **kwargs)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    src = tmp_path_factory.mktemp("src")
    for name in SOURCES:
        source = REPO / name
        if source.is_dir():
            shutil.copytree(source, src / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy(source, src / name)
    dist = tmp_path_factory.mktemp("dist")
    run(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-w", dist, src)
    (built,) = dist.glob("lerobot_policy_caril-*.whl")
    return built


@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory) -> Path:
    venv = tmp_path_factory.mktemp("venv")
    run(sys.executable, "-m", "venv", "--without-pip", venv)
    python = venv / "bin" / "python"
    run(sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index", wheel)
    deps = tmp_path_factory.mktemp("deps")
    for entry in Path(sysconfig.get_paths()["purelib"]).iterdir():
        if not entry.name.startswith(OURS):
            (deps / entry.name).symlink_to(entry)
    purelib = run(python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])").stdout.strip()
    (Path(purelib) / "_test_dependencies.pth").write_text(f"import site; site.addsitedir({str(deps)!r})\n")
    return venv


def test_the_wheel_ships_the_code_and_the_card_template(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    assert "caril_policy/data/hub/caril_dataset_card.md" in names
    assert "lerobot_policy_caril/__init__.py" in names
    assert not [n for n in names if n.startswith(("tests/", "benchmarks/", "configs/"))]


def test_the_installed_package_is_the_wheel(venv):
    result = run(venv / "bin" / "python", "-c", "import caril_policy, site; print(caril_policy.__file__)")
    assert Path(result.stdout.strip()).is_relative_to(venv)


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_command_starts(venv, script):
    result = run(venv / "bin" / script, "--help")
    assert result.stdout.startswith("usage: " + script)


def test_caril_hub_card_renders_the_packaged_template(venv, steering_dataset, tmp_path):
    result = run(venv / "bin" / "caril-hub", "card", "--root", steering_dataset.root)
    assert "## Steering classes" in result.stdout  # our template
    assert "This dataset was created using [LeRobot]" in result.stdout  # LeRobot's card around it


def test_lerobot_train_discovers_the_installed_plugin(venv, steering_dataset, tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    result = run(
        venv / "bin" / "python", "-m", "lerobot.scripts.lerobot_train",
        "--policy.type=caril", "--dataset.repo_id=local/synthetic", f"--dataset.root={steering_dataset.root}",
        "--policy.backbone=pilotnet", "--policy.pretrained_backbone_weights=null", "--policy.device=cpu",
        "--policy.push_to_hub=false", "--steps=1", "--batch_size=8", "--num_workers=0",
        f"--output_dir={tmp_path / 'run'}",
        env=env,
    )  # fmt: skip
    assert "CARIL frame cache for local/synthetic: decoded" in result.stdout + result.stderr
    config = json.loads((tmp_path / "run/checkpoints/last/pretrained_model/config.json").read_text())
    assert config["type"] == "caril"
