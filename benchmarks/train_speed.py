"""Training throughput of ``lerobot-train --policy.type=caril``: how much of each step is the update.

For each setup (the quickstart: pilotnet at 64x64, batch 64; resnet18 at 160x160, batch 32) a dataset
is recorded once with caril-collect (kept under ``outputs/bench/train_speed``), then the real
``lerobot-train`` (``configs/train_quickstart.json`` plus overrides) runs in turn, repeated:

* ``shipped``: LeRobot's own reader (``CARIL_FRAME_CACHE_GB=0``), ``--num_workers=0``: the "before";
* ``shipped, 2 workers``: LeRobot's reader in two DataLoader worker processes;
* ``frame cache``: CARIL's decoded-frame cache (the default), ``--num_workers=0``: the "after".

Times are LeRobot's own per-step averages from its log, the first log window skipped: ``updt_s``
(forward, backward, optimizer step: the limit, the update alone with its inputs in memory) and
``data_s`` (fetching the batch plus the preprocessor). Ratio = updt_s / (updt_s + data_s) of the same
run, i.e. the training rate against the update-only rate; target >= 0.85 for the quickstart.
``--threads`` sets torch's intra-op threads (``OMP_NUM_THREADS``; default: torch's own, one per core).
On a machine shared with other jobs two threads wait on each other at every op (10x slower updates
measured here), one thread does not::

    .venv/bin/python benchmarks/train_speed.py --repeats 2 [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from record_speed import machine

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
DATA = ROOT / "outputs" / "bench" / "train_speed"
TARGET = 0.85
SETUPS = {
    "quickstart": {"image": 64, "steps": 180, "log_freq": 30, "args": []},
    "resnet18": {"image": 160, "steps": 30, "log_freq": 6, "args": ["--policy.backbone=resnet18", "--batch_size=32"]},
}
MODES = {
    "shipped": ({"CARIL_FRAME_CACHE_GB": "0"}, 0),
    "shipped, 2 workers": ({"CARIL_FRAME_CACHE_GB": "0"}, 2),
    "frame cache": ({}, 0),
}
TIMINGS = re.compile(r"updt_s:([\d.]+) data_s:([\d.]+)")
CACHE_BUILD = re.compile(r"into memory in ([\d.]+) s")


def dataset(image: int, episodes: int) -> Path:
    """A caril-collect dataset at ``image`` x ``image`` (recorded once, then reused)."""
    from caril_policy.data.lerobot_io import dataset_problem

    root = DATA / f"raw{image}_e{episodes}"
    if dataset_problem(root) is not None:
        command = [str(BIN / "caril-collect"), "--output", str(root), "--image-size", str(image)]
        command += ["--episodes", str(episodes), "--steering-range", "30", "--overwrite"]
        subprocess.run(command, check=True, capture_output=True)
    return root


def train(root: Path, setup: dict, env: dict[str, str], workers: int) -> tuple[float, float, float | None]:
    """LeRobot's mean ``updt_s`` and ``data_s`` over the log windows after the first, and the seconds the
    frame cache took to build (``None`` without it)."""
    with tempfile.TemporaryDirectory(prefix="caril-train-speed-") as out:
        command = [
            str(BIN / "lerobot-train"), f"--config_path={ROOT / 'configs' / 'train_quickstart.json'}",
            f"--dataset.root={root}", f"--output_dir={out}/run", f"--steps={setup['steps']}",
            f"--log_freq={setup['log_freq']}", "--save_checkpoint=false", f"--num_workers={workers}", *setup["args"],
        ]  # fmt: skip
        result = subprocess.run(command, capture_output=True, text=True, env={**os.environ, **env}, check=False)
    if result.returncode != 0:
        raise RuntimeError(result.stdout[-2000:] + result.stderr[-2000:])
    log = result.stdout + result.stderr
    windows = [(float(u), float(d)) for u, d in TIMINGS.findall(log)][1:]
    build = CACHE_BUILD.search(log)
    return (
        statistics.mean(u for u, _ in windows),
        statistics.mean(d for _, d in windows),
        float(build[1]) if build else None,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--setups", default=",".join(SETUPS), help=f"comma-separated, from {list(SETUPS)}")
    parser.add_argument("--episodes", type=int, default=2, help="recorded episodes per (town, route)")
    parser.add_argument("--repeats", type=int, default=2, help="runs of each mode, interleaved")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (OMP_NUM_THREADS)")
    args = parser.parse_args()
    threads = {} if args.threads is None else {"OMP_NUM_THREADS": str(args.threads)}
    print(f"{machine()}, torch threads: {args.threads or 'default'}", flush=True)
    print("| setup | mode | updt_s | data_s | steps/s | ratio (target >= 0.85) |\n|---|---|---|---|---|---|")
    for name in args.setups.split(","):
        setup = SETUPS[name]
        root = dataset(setup["image"], args.episodes)
        runs: dict[str, list[tuple[float, float, float | None]]] = {mode: [] for mode in MODES}
        for _ in range(args.repeats):
            for mode, (env, workers) in MODES.items():
                runs[mode].append(train(root, setup, {**env, **threads}, workers))
                update, data, _ = runs[mode][-1]
                print(f"  {name}, {mode}: updt_s {update:.4f} data_s {data:.4f}", file=sys.stderr, flush=True)
        for mode, timings in runs.items():
            update = statistics.mean(u for u, _, _ in timings)
            data = statistics.mean(d for _, d, _ in timings)
            ratio = update / (update + data)
            flag = "" if name != "quickstart" or ratio >= TARGET else " (missed)"
            label = f"{name} ({setup['image']}x{setup['image']})"
            print(
                f"| {label} | {mode} | {update:.4f} | {data:.4f} | {1 / (update + data):.1f} | {ratio:.2f}{flag} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
