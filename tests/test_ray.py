"""caril-eval and caril-collect on a Ray cluster that the test starts (``ray start --head`` on 127.0.0.1, 2 CPUs)
and stops: the same bytes as the local pool, a killed worker's job retried by Ray or reported with the finished
jobs kept for the rerun, and ``--executor ray`` refused before any work where Ray is not installed. Also
caril-eval's rerun after a killed worker, on the local pool and on Ray: only the missing jobs run, and the output
is the uninterrupted run's, byte for byte."""

from __future__ import annotations

import json
import os
import secrets
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from caril_policy.data.collect import cli as collect
from caril_policy.data.collect.shards import staging_dir_for
from caril_policy.evaluation.cli import build_parser
from caril_policy.evaluation.closed_loop.job_cache import RESULT, JobCache, cache_dir_for
from caril_policy.evaluation.closed_loop.jobs import checkpoint_jobs
from caril_policy.evaluation.plan import build_plan
from caril_policy.executor import INSTALL, TEST_KILL_ENV
from tests.test_data_support import read_table

BIN = Path(sys.executable).parent
ROOT = Path(__file__).parents[1]
COLLECT = [
    "--towns", "town_a", "--routes", "straight,one_turn", "--episodes", 2, "--max-steps", 12, "--image-size", 32,
    "--steering-range", 30, "--seed", 7, "--repo-id", "local/tiny",
]  # fmt: skip
# Three arm x run jobs: on two workers the third starts once one has finished.
THREE_JOBS = ["--arms", "caril,regression,classification_only", "--conditions", "nominal", "--scenarios", 2,
              "--n-points", 50]  # fmt: skip
RUN_SPECIFIC = ("command", "workers", "timing")  # the keys of caril.json that name the run, not the data


def run(module: str, *args, env: dict | None = None, check: bool = True) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", module, *map(str, args)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600, env=env)
    if check:
        assert result.returncode == 0, f"{module} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def ray_address(tmp_path_factory):
    """The address of a Ray head started here with 2 CPUs, stopped (with its workers) after. Ray replaces
    127.0.0.1 by the machine's address unless it is told this is no cluster (its setting for laptops,
    ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``): then the head, its workers and the commands' drivers listen on
    127.0.0.1 only. Every port is a free one, not Ray's fixed defaults. The cluster takes a fresh token (Ray's
    token authentication, the default for every cluster since Ray 2.61), which every command run here sends."""
    pytest.importorskip("ray", reason=f"the Ray tests need the ray extra: {INSTALL}")
    port, client, agent = (free_port() for _ in range(3))
    log = (tmp_path_factory.mktemp("ray") / "head.log").open("w")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # for the head and every command run here
        patch.setenv("RAY_USAGE_STATS_ENABLED", "0")
        patch.setenv("RAY_AUTH_MODE", "token")
        patch.setenv("RAY_AUTH_TOKEN", secrets.token_hex(32))
        head = subprocess.Popen(
            [str(BIN / "ray"), "start", "--head", "--block", f"--port={port}", "--node-ip-address=127.0.0.1",
             f"--ray-client-server-port={client}", f"--dashboard-agent-listen-port={agent}", "--num-cpus=2",
             "--include-dashboard=false", "--disable-usage-stats"],
            stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        try:
            deadline = time.monotonic() + 120
            status = [str(BIN / "ray"), "status", f"--address=127.0.0.1:{port}"]
            while subprocess.run(status, capture_output=True).returncode:
                assert head.poll() is None and time.monotonic() < deadline, Path(log.name).read_text()[-3000:]
                time.sleep(2)
            yield f"127.0.0.1:{port}"
        finally:
            head.terminate()  # ray start --block stops every process of the cluster when it is terminated
            try:
                head.wait(timeout=90)
            except subprocess.TimeoutExpired:
                head.kill()
                head.wait()
            log.close()


def same_files(a: Path, b: Path, skip: tuple[str, ...] = ()) -> list[str]:
    """The relative paths of every file under ``a`` (but ``skip``), after checking ``b`` has the same bytes."""
    files = sorted(p.relative_to(a).as_posix() for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b).as_posix() for p in b.rglob("*") if p.is_file())
    for name in files:
        if name not in skip:
            assert (a / name).read_bytes() == (b / name).read_bytes(), name
    return files


def same_dataset(a: Path, b: Path) -> None:
    """Byte-identical data, episodes, tasks and info; the same stats (LeRobot's aggregation writes their keys in
    an order that varies from process to process) and the same caril.json but for what names the run."""
    same_files(a, b, skip=("meta/stats.json", "meta/caril.json"))
    assert json.loads((a / "meta/stats.json").read_text()) == json.loads((b / "meta/stats.json").read_text())
    caril_a, caril_b = (json.loads((root / "meta/caril.json").read_text()) for root in (a, b))
    for caril in (caril_a, caril_b):
        for key in RUN_SPECIFIC:
            caril["collection"].pop(key, None)
            caril.pop(key, None)
    assert caril_a == caril_b


@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> Path:
    """The tiny collection by the local pool (2 forked workers)."""
    out = tmp_path_factory.mktemp("local") / "tiny"
    assert collect.main(["--output", str(out), *map(str, COLLECT), "--workers", "2"]) == 0
    return out


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """One tiny training run (2 steps) on a tiny collection: what caril-eval evaluates."""
    work = tmp_path_factory.mktemp("trained")
    run("caril_policy.data.collect.cli", "--output", work / "raw", "--scenarios", "train", "--episodes", 4,
        "--max-steps", 40, "--image-size", 64, "--steering-range", 30, "--workers", 2)  # fmt: skip
    run("caril_policy.data.prepare.cli", "--input", work / "raw", "--output", work / "prepared", "--train-towns", "",
        "--split-towns", "train")  # fmt: skip
    train = subprocess.run(
        [str(BIN / "lerobot-train"), f"--config_path={ROOT / 'configs' / 'train_quickstart.json'}",
         f"--dataset.root={work / 'prepared' / 'train'}", f"--output_dir={work / 'train'}", "--steps=2",
         "--save_freq=2", "--batch_size=8", "--log_freq=1"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert train.returncode == 0, train.stderr[-3000:]
    return work / "train"


@pytest.fixture(scope="module")
def uninterrupted(trained, tmp_path_factory) -> Path:
    """The three-job caril-eval, uninterrupted, on the local pool."""
    out = tmp_path_factory.mktemp("uninterrupted") / "eval"
    run("caril_policy.evaluation.cli", "--train-dir", trained, *THREE_JOBS, "--workers", 2, "--output", out)
    return out


def test_one_worker_writes_the_two_workers_bytes(trained, uninterrupted, tmp_path):
    out = tmp_path / "eval"
    run("caril_policy.evaluation.cli", "--train-dir", trained, *THREE_JOBS, "--workers", 1, "--output", out)
    assert {"results.json", "trials.csv", "report.md"} <= set(same_files(uninterrupted, out))


def test_caril_eval_on_ray_writes_the_local_pools_bytes_and_ray_reruns_a_killed_workers_job(
    trained, uninterrupted, ray_address, tmp_path
):
    kill = {TEST_KILL_ENV: f"1:1:{tmp_path / 'tries'}"}  # the second job's worker dies on its first try
    on_ray = tmp_path / "ray"
    run(
        "caril_policy.evaluation.cli", "--train-dir", trained, *THREE_JOBS, "--executor", "ray", "--ray-address",
        ray_address, "--output", on_ray, env={**os.environ, **kill},
    )  # fmt: skip
    assert len(list((tmp_path / "tries").iterdir())) == 1  # the hook did kill a worker, and Ray ran the job again
    assert any(name.startswith("trials/") for name in same_files(uninterrupted, on_ray))


def console(script: str, *args, env: dict | None = None) -> subprocess.CompletedProcess:
    """A console script (``caril_eval``, ...: its failures end in one sentence) in a fresh interpreter."""
    code = f"import sys; from caril_policy.cli_support import {script}; sys.exit({script}())"
    command = [sys.executable, "-c", code, *map(str, args)]
    return subprocess.run(command, capture_output=True, text=True, timeout=600, env=env)


def one_sentence(failed: subprocess.CompletedProcess, prog: str) -> str:
    """The last line of a command that failed with one sentence and no traceback."""
    assert failed.returncode == 1 and "Traceback" not in failed.stderr, failed.stderr[-3000:]
    last = failed.stderr.strip().splitlines()[-1]
    assert last.startswith(f"{prog}: ") and last.endswith("(set CARIL_DEBUG=1 to see the traceback)")
    return last


def job_keys(*args) -> set[str]:
    """The cache keys of every job of the caril-eval command line ``args``, computed as the command does."""
    plan = build_plan(**vars(build_parser().parse_args(list(map(str, args)))))
    cache = JobCache(plan)
    return {cache.key(label, job) for label in plan.labels for job in checkpoint_jobs(plan, label)}


def killed_then_rerun(trained: Path, uninterrupted: Path, tmp_path: Path, *where) -> str:
    """caril-eval ``where`` with the third job's worker killed on every try, then the same command again: the
    failure's last line (checked: one sentence, the finished jobs kept) once the rerun is checked (it runs only the
    missing jobs, its output is the uninterrupted run's bytes, and the cache is gone)."""
    out = tmp_path / "eval"
    base = ["--train-dir", trained, *THREE_JOBS, "--output", out]
    args = [*base, *where]
    last = one_sentence(
        console("caril_eval", *args, env={**os.environ, TEST_KILL_ENV: f"2:9:{tmp_path / 'tries'}"}), "caril-eval"
    )
    cache = cache_dir_for(out)
    kept = [entry for entry in cache.iterdir() if (entry / RESULT).is_file()]
    assert 1 <= len(kept) <= 2 and sorted(p.name for p in cache.iterdir()) == sorted(p.name for p in kept)
    job = "jobs are" if len(kept) > 1 else "job is"
    assert f"; {len(kept)} finished arm x run {job} kept in {cache}: run the same command again to finish" in last
    assert not out.exists() and not out.with_name("eval.partial").exists()  # issue 22: nothing that looks finished
    assert {p.name for p in kept} < job_keys(*base)  # the same keys whichever executor runs the jobs
    resumed = console("caril_eval", *args)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert (
        f"{len(kept)} of 3 arm x run jobs kept from an earlier try in {cache}, {3 - len(kept)} to run" in resumed.stdout
    )
    same_files(uninterrupted, out)
    assert not cache.exists()
    return last


def test_caril_eval_with_a_killed_pool_worker_keeps_the_finished_jobs_and_the_rerun_runs_only_the_rest(
    trained, uninterrupted, tmp_path
):
    last = killed_then_rerun(trained, uninterrupted, tmp_path, "--workers", 2)
    assert "an evaluation worker process died (killed, or out of memory; fewer --workers need less) after" in last


def test_a_changed_plan_or_checkpoint_reuses_no_kept_job(trained, tmp_path):
    args = ["--train-dir", trained, *THREE_JOBS, "--output", tmp_path / "eval"]
    keys = job_keys(*args)
    assert len(keys) == 3 and job_keys(*args, "--workers", 2) == keys  # where the jobs run is not part of it
    assert not keys & job_keys(*args, "--seed", 1)
    weights = next(trained.rglob("model.safetensors"))
    status = weights.stat()
    try:
        os.utime(weights, ns=(status.st_atime_ns, status.st_mtime_ns + 1_000_000_000))  # a retrained checkpoint
        assert not keys & job_keys(*args)
    finally:
        os.utime(weights, ns=(status.st_atime_ns, status.st_mtime_ns))
    assert job_keys(*args) == keys


def test_caril_eval_on_ray_with_a_lost_worker_names_the_job_and_the_rerun_runs_only_the_rest(
    trained, uninterrupted, ray_address, tmp_path
):
    last = killed_then_rerun(trained, uninterrupted, tmp_path, "--executor", "ray", "--ray-address", ray_address)
    run_name = trained.resolve().name
    assert f"caril-eval: the classification_only arm of run {run_name} (checkpoint " in last
    assert "its Ray worker was lost 3 times (" in last


def test_caril_collect_on_ray_reports_a_lost_job_keeps_the_finished_ones_and_resume_completes(
    collected, ray_address, tmp_path
):
    out = tmp_path / "tiny"
    always = {TEST_KILL_ENV: f"2:9:{tmp_path / 'tries'}"}  # the third episode's worker dies on every try
    args = ["--output", out, *COLLECT, "--executor", "ray", "--ray-address", ray_address]
    last = one_sentence(console("caril_collect", *args, env={**os.environ, **always}), "caril-collect")
    assert last.startswith("caril-collect: episode 2 (town_a one_turn") and "Ray worker was lost 3 times" in last
    staging = staging_dir_for(out)
    assert f"finished episodes stay in {staging}: rerun the same command with --resume to finish" in last
    assert not out.exists()
    kept = sorted(p.name for p in (staging / "shards").iterdir())
    # Episode 2 starts when a CPU frees, so one episode at least has finished (and is kept) before it fails.
    assert "episode-000002" not in kept and 1 <= len(kept) <= 3
    resumed = run("caril_policy.data.collect.cli", *args, "--resume")
    assert f"{len(kept)} of 4 episodes already recorded, {4 - len(kept)} to go" in resumed.stdout
    same_dataset(collected, out)
    assert not staging.exists()


def _numbers(fit: dict) -> list[float]:
    return [fit["frames"], fit["share_of_batches"], *fit["before"].values(), *fit["after"].values()]


def test_caril_dagger_on_ray_names_a_lost_chain_and_resumed_gives_the_local_runs_results(
    trained, ray_address, tmp_path
):
    dagger = [
        "--checkpoint", trained, "--dataset", trained.parent / "prepared" / "train", "--strategies", "bc,dagger",
        "--rounds", 1, "--labels-per-round", 20, "--scenarios-per-round", 1, "--steps-per-round", 2,
        "--eval-scenarios", 2, "--max-steps", 30,
    ]  # fmt: skip
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    run("caril_policy.dagger.cli", *dagger, "--output", local)
    on_ray_args = [*dagger, "--output", on_ray, "--executor", "ray", "--ray-address", ray_address]
    always = {TEST_KILL_ENV: f"2:9:{tmp_path / 'tries'}"}  # the dagger chain's worker dies on every try
    last = one_sentence(console("caril_dagger", *on_ray_args, env={**os.environ, **always}), "caril-dagger")
    assert last.startswith("caril-dagger: the dagger rounds of ") and "Ray worker was lost 3 times" in last
    assert f"the finished stages stay in {on_ray}: rerun the same command with --resume to finish" in last
    run("caril_policy.dagger.cli", *on_ray_args, "--resume")
    results = [json.loads((out / "results.json").read_text()) for out in (local, on_ray)]
    for result in results:
        result.pop("timing")  # the failed try wrote no results.json, so its seconds are not counted
    fits = [
        [_numbers(r.pop("label_fit")) for s in res["strategies"].values() for r in s["rounds"][1:]] for res in results
    ]
    assert results[0] == results[1]
    # Ray's workers run torch on one thread, which rounds its float sums differently: the errors agree to rounding,
    # and the accuracy of a network trained 2 steps (near-tied logits) to a few frames
    assert len(fits[0]) == 2
    for (frames, share, *errors), (frames_ray, share_ray, *errors_ray) in zip(*fits, strict=True):
        assert (frames, share) == (frames_ray, share_ray), fits
        assert errors[0::2] == pytest.approx(errors_ray[0::2], rel=1e-3), fits
        assert errors[1::2] == pytest.approx(errors_ray[1::2], abs=0.1), fits
    evaluations = sorted(p.relative_to(local).as_posix() for p in local.rglob("*eval.json"))
    assert len(evaluations) == 3  # the start and one round of each strategy
    for name in evaluations:  # the same bytes but for the output directory in the checkpoints' paths
        assert (local / name).read_text().replace(str(local), str(on_ray)) == (on_ray / name).read_text(), name
    for strategy in ("bc", "dagger"):  # the same labelled frames (the files differ in datasets' random fingerprint)
        labels = Path("train") / strategy / "round_1" / "labels"
        assert read_table(local / labels).to_pandas().equals(read_table(on_ray / labels).to_pandas())
        assert (local / labels / "meta/info.json").read_bytes() == (on_ray / labels / "meta/info.json").read_bytes()


@pytest.mark.parametrize(
    "module, args",
    [
        ("caril_policy.evaluation.cli", ["--checkpoint", "none", "--output", "{out}"]),
        ("caril_policy.data.collect.cli", ["--output", "{out}", *COLLECT]),
        ("caril_policy.dagger.cli", ["--checkpoint", "none", "--dataset", "none", "--output", "{out}"]),
    ],
)
def test_executor_ray_without_ray_installed_is_refused_before_any_work(module, args, tmp_path):
    """Ray's absence is simulated in a fresh interpreter: ``sys.modules["ray"] = None`` makes every
    ``import ray`` (and ``importlib.util.find_spec("ray")``) fail as if the package were not installed."""
    out = tmp_path / "out"
    argv = [str(a).format(out=out) for a in args] + ["--executor", "ray"]
    code = f"import sys; sys.modules['ray'] = None; from {module} import main; sys.exit(main({argv!r}))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 2, result.stderr[-2000:]
    assert f"--executor ray needs Ray, which is not installed here: {INSTALL}" in result.stderr.splitlines()[-1]
    assert not out.exists() and not staging_dir_for(out).exists()


def test_a_ray_address_without_a_cluster_is_refused_before_any_work(tmp_path, capsys):
    pytest.importorskip("ray", reason=f"the Ray tests need the ray extra: {INSTALL}")
    out, address = tmp_path / "tiny", f"127.0.0.1:{free_port()}"
    with pytest.raises(SystemExit) as refused:
        collect.main(["--output", str(out), *map(str, COLLECT), "--executor", "ray", "--ray-address", address])
    assert refused.value.code == 2
    assert f"--ray-address {address}: no Ray cluster answers at" in capsys.readouterr().err
    assert not out.exists() and not staging_dir_for(out).exists()
