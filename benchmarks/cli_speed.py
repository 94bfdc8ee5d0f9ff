"""Start time of the ``caril-*`` commands: ``<command> --help``, against the limit of 2 s.

For each console script of the package: the median wall time of ``--help`` over ``--repeats`` runs,
next to a bare ``python -c pass`` (the interpreter's own start) and the three slowest packages its
``--help`` imports (``python -X importtime``, cumulative seconds)::

    .venv/bin/python benchmarks/cli_speed.py --repeats 5
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import time
import tomllib
from pathlib import Path

from record_speed import machine

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
LIMIT_S = 2.0
IMPORT_LINE = re.compile(r"import time:\s+\d+ \|\s+(\d+) \| +(\S+)$")


def median_seconds(command: list[str], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        subprocess.run(command, check=True, capture_output=True)
        times.append(time.perf_counter() - started)
    return statistics.median(times)


def slowest_imports(entry_point: str, count: int = 3) -> str:
    """The ``count`` slowest packages (not this project's) that ``module:function --help`` imports."""
    module, _, function = entry_point.partition(":")
    code = f"from {module} import {function}\ntry:\n    {function}(['--help'])\nexcept SystemExit:\n    pass"
    result = subprocess.run([sys.executable, "-X", "importtime", "-c", code], capture_output=True, text=True)
    packages: dict[str, float] = {}
    for line in result.stderr.splitlines():
        match = IMPORT_LINE.match(line)
        if match and "." not in match[2] and match[2] not in sys.stdlib_module_names:
            packages[match[2]] = max(packages.get(match[2], 0.0), int(match[1]) / 1e6)
    packages.pop("caril_policy", None)
    top = sorted(packages.items(), key=lambda item: -item[1])[:count]
    return ", ".join(f"{name} {seconds:.2f}" for name, seconds in top)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    print(machine())
    bare = median_seconds([sys.executable, "-c", "pass"], args.repeats)
    print(f"python -c pass: {bare:.2f} s\n")
    print(f"| command | --help s (limit {LIMIT_S:g}) | slowest imports (s) |\n|---|---|---|")
    for script, entry_point in scripts.items():
        seconds = median_seconds([str(BIN / script), "--help"], args.repeats)
        flag = "" if seconds <= LIMIT_S else " (over)"
        print(f"| {script} | {seconds:.2f}{flag} | {slowest_imports(entry_point)} |")


if __name__ == "__main__":
    main()
