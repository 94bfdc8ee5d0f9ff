"""caril-eval's closed loop on Ray against the local pool, on the same cores: the engine's overhead per job.

Builds a small trained run (caril-collect, caril-prepare, lerobot-train), starts a Ray head on 127.0.0.1
with as many CPUs as ``--workers`` (``ray start --head``: the time it takes is printed apart), then runs the
same caril-eval, in turn, with the local pool (``--workers N``) and on that cluster (``--executor ray
--ray-address``), each a fresh command (so Ray's workers start, and import torch and LeRobot, in every run,
as they do for a user). The closed-loop time is tqdm's elapsed time of the closed-loop bar (from the pool's
start to the last job); ratio = Ray / local pool (limit 1.25), overhead per job = (Ray - local) / jobs.
The two outputs are checked to be byte-identical::

    .venv/bin/python benchmarks/ray_eval_speed.py --scenarios 8 --repeats 2
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent
ROOT = Path(__file__).parents[1]
LIMIT = 1.25


def machine() -> str:
    load = os.getloadavg()[0]
    return f"{os.cpu_count()} cores, Python {platform.python_version()}, load avg {load:.2f} at start"


def run(*command, env: dict | None = None) -> tuple[float, str]:
    started = time.perf_counter()
    result = subprocess.run([str(c) for c in command], capture_output=True, text=True, env=env)
    if result.returncode:
        sys.exit(f"{command[0]} failed:\n{result.stdout[-2000:]}\n{result.stderr[-2000:]}")
    return time.perf_counter() - started, result.stdout + result.stderr


def trained_run(work: Path, episodes: int, steps: int) -> Path:
    """A lerobot-train output_dir on a small recording of the training roads."""
    python = sys.executable
    run(python, "-m", "caril_policy.data.collect.cli", "--output", work / "raw", "--scenarios", "train", "--episodes",
        episodes, "--max-steps", 80, "--image-size", 64, "--steering-range", 30, "--workers", 2)  # fmt: skip
    run(python, "-m", "caril_policy.data.prepare.cli", "--input", work / "raw", "--output", work / "prepared",
        "--train-towns", "", "--split-towns", "train")  # fmt: skip
    run(BIN / "lerobot-train", f"--config_path={ROOT / 'configs' / 'train_quickstart.json'}",
        f"--dataset.root={work / 'prepared' / 'train'}", f"--output_dir={work / 'train'}", f"--steps={steps}",
        f"--save_freq={steps}", "--batch_size=16")  # fmt: skip
    return work / "train"


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def closed_loop_seconds(log: str) -> float:
    """tqdm's elapsed time on the closed-loop bar's last update, e.g. ``4/4 [01:02<00:00``."""
    found = re.findall(r"closed loop [^|]*\|[^|]*\| (\d+)/\1 \[(?:(\d+):)?(\d+):(\d+)<", log)
    hours, minutes, seconds = (int(x or 0) for x in found[-1][1:])
    return 3600 * hours + 60 * minutes + seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenarios", type=int, default=8, help="scenarios per condition")
    parser.add_argument("--arms", default="caril,regression,caril_expected,mc_dropout")
    parser.add_argument("--conditions", default="nominal,held_out")
    parser.add_argument("--workers", type=int, default=2, help="local pool processes = the Ray head's CPUs")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=8, help="recorded episodes for the trained run")
    parser.add_argument("--steps", type=int, default=20, help="training steps")
    parser.add_argument("--train-dir", type=Path, default=None, help="an existing lerobot-train output_dir to use")
    parser.add_argument("--work", type=Path, default=None, help="keep the files here (default: a temporary dir)")
    args = parser.parse_args()

    work = args.work or Path(tempfile.mkdtemp(prefix="ray_eval_speed_"))
    print(machine())
    train = args.train_dir or trained_run(work, args.episodes, args.steps)
    port, client, agent = (free_port() for _ in range(3))
    address = f"127.0.0.1:{port}"
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # a one-machine Ray: everything on 127.0.0.1
    started = time.perf_counter()
    head = subprocess.Popen(
        [str(BIN / "ray"), "start", "--head", "--block", f"--port={port}", "--node-ip-address=127.0.0.1",
         f"--ray-client-server-port={client}", f"--dashboard-agent-listen-port={agent}",
         f"--num-cpus={args.workers}", "--include-dashboard=false", "--disable-usage-stats"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        while subprocess.run([str(BIN / "ray"), "status", f"--address={address}"], capture_output=True).returncode:
            if head.poll() is not None or time.perf_counter() - started > 120:
                sys.exit("the Ray head did not start")
            time.sleep(1)
        print(f"ray start --head: ready in {time.perf_counter() - started:.1f} s")
        common = ["--train-dir", train, "--arms", args.arms, "--conditions", args.conditions,
                  "--scenarios", args.scenarios, "--n-points", 100]  # fmt: skip
        modes = {"local pool": ["--workers", args.workers], "Ray": ["--executor", "ray", "--ray-address", address]}
        jobs = len(args.arms.split(","))
        rows = {mode: [] for mode in modes}
        for repeat in range(args.repeats):
            for mode, extra in modes.items():
                output = work / f"eval_{mode.replace(' ', '_')}_{repeat}"
                shutil.rmtree(output, ignore_errors=True)
                wall, log = run(
                    sys.executable, "-m", "caril_policy.evaluation.cli", *common, *extra, "--output", output
                )
                rows[mode].append((wall, closed_loop_seconds(log)))
                print(f"{mode}, run {repeat + 1}: wall {wall:.1f} s, closed loop {rows[mode][-1][1]:.0f} s", flush=True)
        for name in ("results.json", "trials.csv"):
            same = (work / "eval_local_pool_0" / name).read_bytes() == (work / "eval_Ray_0" / name).read_bytes()
            print(f"{name}: {'byte-identical' if same else 'DIFFERENT'} on both executors")
    finally:
        head.terminate()
        head.wait(timeout=90)
    print("\n| executor | jobs | wall s | closed loop s | s per job |\n|---|---|---|---|---|")
    mean = {mode: [sum(x) / len(x) for x in zip(*values, strict=True)] for mode, values in rows.items()}
    for mode, (wall, loop) in mean.items():
        print(f"| {mode} ({args.workers} CPUs) | {jobs} | {wall:.1f} | {loop:.1f} | {loop / jobs * args.workers:.1f} |")
    ratio = mean["Ray"][1] / mean["local pool"][1]
    overhead = (mean["Ray"][1] - mean["local pool"][1]) / jobs * args.workers
    verdict = "met" if ratio <= LIMIT else "missed"
    print(f"\nclosed loop Ray / local pool: {ratio:.2f} (limit {LIMIT}: {verdict}); overhead {overhead:.1f} s per job")


if __name__ == "__main__":
    main()
