"""The caril-* commands parse their arguments before importing torch, LeRobot or datasets, and LeRobot's
plugin discovery still registers everything (start times: benchmarks/cli_speed.py)."""

import ast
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


def _imports(tree):
    """(module-level?, imported module) of every import in ``tree``."""
    body_level = {id(node) for node in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            yield id(node) in body_level, node.module
        elif isinstance(node, ast.Import):
            for alias in node.names:
                yield id(node) in body_level, alias.name


# Function bodies that import a project module: each command's one import of its runner, after parsing, and
# the exceptions docs/layout.md gives a reason for.
DEFERRED = {
    ("caril_policy/evaluation/cli.py", "caril_policy.evaluation.pipeline"),
    ("caril_policy/evaluation/cli.py", "caril_policy.evaluation.plan"),
    ("caril_policy/evaluation/offline/calibrate.py", "caril_policy.evaluation.offline"),
    ("caril_policy/dagger/cli.py", "caril_policy.dagger"),
    ("caril_policy/data/collect/cli.py", "caril_policy.data.collect.runner"),
    ("caril_policy/data/prepare/cli.py", "caril_policy.data.prepare.runner"),
    ("caril_policy/data/prepare/cli.py", "caril_policy.steering"),
    ("caril_policy/rover/cli.py", "caril_policy.rover"),
    ("caril_policy/data/hub/cli.py", "caril_policy.data.hub"),
    ("caril_policy/lerobot_patches.py", "caril_policy.configuration_caril"),
    ("caril_policy/lerobot_patches.py", "caril_policy.dataset_check"),
    ("caril_policy/lerobot_patches.py", "caril_policy.modeling_caril"),
    ("caril_policy/lerobot_patches.py", "caril_policy.frame_cache"),
    ("caril_policy/lerobot_patches.py", "caril_policy.sim.lerobot_env"),
    ("caril_policy/configuration_caril.py", "caril_policy.sim.world"),
    ("caril_policy/sim/world.py", "caril_policy.sim.camera"),
    ("caril_policy/sim/world.py", "caril_policy.sim.corruption"),
    ("caril_policy/sim/world.py", "caril_policy.sim.raster"),
    ("caril_policy/data/metadata.py", "caril_policy.steering"),
    ("caril_policy/data/hub/cards.py", "caril_policy.steering"),
}


def test_no_library_module_imports_a_command_line_and_project_imports_sit_at_the_top():
    deferred, cli_imports = set(), set()
    for path in sorted((REPO / "caril_policy").rglob("*.py")):
        name = path.relative_to(REPO).as_posix()
        for at_top, module in _imports(ast.parse(path.read_text())):
            if module.split(".")[-1] == "cli":
                cli_imports.add((name, module))
            if not at_top and module.split(".")[0] == "caril_policy":
                deferred.add((name, module))
    assert cli_imports == set()
    assert deferred == DEFERRED
