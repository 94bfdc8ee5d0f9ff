"""The caril-* commands parse their arguments before importing torch, LeRobot or datasets, and LeRobot's
plugin discovery still registers everything (start times: benchmarks/cli_speed.py)."""

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).parents[1]
SCRIPTS = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
HEAVY = ("torch", "lerobot", "datasets")


def python(code: str) -> str:
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout.strip()


@pytest.mark.parametrize("script", SCRIPTS)
def test_help_loads_no_heavy_library(script):
    module, _, function = SCRIPTS[script].partition(":")
    loaded = python(
        f"import sys\nfrom {module} import {function}\ntry:\n    {function}(['--help'])\nexcept SystemExit:\n    pass\n"
        f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))"
    )
    assert loaded.splitlines()[-1] == "[]"


def test_lerobots_plugin_discovery_registers_the_policy_the_scheduler_and_the_env():
    registered = python(
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "register_third_party_plugins()\n"
        "from lerobot.configs import PreTrainedConfig\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "from lerobot.optim.schedulers import LRSchedulerConfig\n"
        "import gymnasium\n"
        "print(PreTrainedConfig.get_choice_class('caril').__name__,"
        " LRSchedulerConfig.get_choice_class('exponential_decay').__name__,"
        " EnvConfig.get_choice_class('caril_driving').__name__, 'caril/Driving-v0' in gymnasium.registry)"
    )
    assert registered == "CarilConfig ExponentialDecaySchedulerConfig CarilDrivingEnvConfig True"
