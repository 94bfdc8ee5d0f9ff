"""Recording the planned episodes into finished shards: in this process, in a pool of forked workers, or as
Ray tasks (:mod:`caril_policy.executor`; each worker publishes its shard into the staging directory)."""

from __future__ import annotations

import os
import shutil
import signal
import time
import warnings
from pathlib import Path
from typing import Any

from caril_policy.cli_support import StoppedError
from caril_policy.data.collect.dart import drive, episode_route, make_env
from caril_policy.data.collect.shards import Staging
from caril_policy.data.metadata import build_task, raw_frame, uses_video
from caril_policy.executor import LOCAL, Executor, kill_hook, run_on_ray
from caril_policy.lerobot_patches import cache_task_index, lerobot_speedups, quiet_datasets

TEST_INTERRUPT_ENV = "CARIL_COLLECT_TEST_INTERRUPT"

_WORKER: dict[str, Any] = {}  # what a worker process records with: its plan, staging and envs


def _init_worker(plan: dict[str, Any], staging_root: str, in_pool: bool) -> None:
    if in_pool:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C
        _die_with_parent()
    _WORKER.clear()
    _WORKER.update(plan=plan, staging=Staging(Path(staging_root)), envs={}, in_pool=in_pool)


def _die_with_parent() -> None:
    """Linux: get SIGKILL when the parent dies, so a killed run leaves no orphaned recorders."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        if os.getppid() == 1:
            os._exit(1)
    except (OSError, AttributeError):
        pass


def _record_task(episode: dict[str, Any]) -> dict[str, Any]:
    if _WORKER["in_pool"]:
        kill_hook(episode["plan_index"])
    with lerobot_speedups(), quiet_datasets():
        return record_episode(episode, _WORKER["plan"], _WORKER["staging"], _WORKER["envs"])


def record_episode(
    episode: dict[str, Any], plan: dict[str, Any], staging: Staging, envs: dict | None = None
) -> dict[str, Any]:
    """Record one planned episode into its own LeRobotDataset and publish it as a finished shard."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    config = plan["config"]
    started = time.perf_counter()
    key = (episode["town"], episode["route"])
    envs = {} if envs is None else envs
    if key not in envs:
        route = episode_route(config, *key, episode.get("scenario_index"))
        envs[key] = make_env(config, route, plan["steering_range_rad"])
    env = envs[key]
    tmp_root = staging.tmp_path(episode["plan_index"])
    if tmp_root.exists():
        shutil.rmtree(tmp_root)
    dataset = LeRobotDataset.create(
        f"{plan['repo_id']}-episode-{episode['plan_index']:06d}",
        fps=config["fps"],
        features=plan["features"],
        root=tmp_root,
        use_videos=uses_video(plan["features"]),
        image_writer_threads=config["image_writer_threads"],
    )
    cache_task_index(dataset.meta)
    task = build_task(*key)
    camera = config["camera"]

    def on_frame(obs, info, executed):
        position = info["position"]
        dataset.add_frame(
            raw_frame(
                camera,
                obs["pixels"][camera],
                task,
                action=info["expert_action"],
                executed_action=executed,
                pose=[position[0], position[1], info["heading"]],
                lane=[info["lateral_offset"], info["heading_error"]],
                progress=[info["progress"], info["progress_fraction"]],
                expert_steering=info["expert_steering"],
            )
        )

    try:
        outcome = drive(env, episode["seed"], config, on_frame)
        dataset.save_episode()
    finally:
        dataset.finalize()
    outcome.pop("expert_steering")
    info = {**episode, **outcome, "seconds": round(time.perf_counter() - started, 3)}
    staging.publish(tmp_root, episode["plan_index"], info)
    return info


def _interrupt_hook() -> tuple[int, int] | None:
    """Test hook ``CARIL_COLLECT_TEST_INTERRUPT=KILL:<n>|INT:<n>``: after n finished episodes of this
    run the main process sends itself SIGKILL (a hard kill: no cleanup, no finalize) or SIGINT (a
    Ctrl-C), at a deterministic point, to test crash safety and --resume."""
    value = os.environ.get(TEST_INTERRUPT_ENV)
    if not value:
        return None
    kind, _, count = value.partition(":")
    signum = {"KILL": signal.SIGKILL, "INT": signal.SIGINT}[kind.upper()]
    return signum, int(count)


def record_pending(
    plan: dict[str, Any], staging: Staging, workers: int, log=print, executor: Executor = LOCAL
) -> dict[str, Any]:
    """Record every planned episode that has no finished shard yet (in ``workers`` processes, or on Ray)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    import tqdm as tqdm_module
    from tqdm import tqdm

    # No tqdm monitor thread: it would make every later fork() (a second collection in the same
    # process, e.g. in tests) fork a multi-threaded process.
    tqdm_module.tqdm.monitor_interval = 0

    done = staging.finished()
    pending = [e for e in plan["episodes"] if e["plan_index"] not in done]
    total = len(plan["episodes"])
    if done:
        log(f"resuming: {len(done)} of {total} episodes already recorded, {len(pending)} to go")
    hook = _interrupt_hook()
    started = time.perf_counter()
    frames = 0
    recorded = 0

    def finished(info):
        nonlocal frames, recorded
        frames += info["frames"]
        recorded += 1
        progress.update(1)
        rate = frames / max(time.perf_counter() - started, 1e-9)
        progress.set_postfix(frames=frames, fps=f"{rate:.0f}")
        if hook and recorded == hook[1]:
            os.kill(os.getpid(), hook[0])

    workers = 1 if executor.on_ray else max(1, min(workers, len(pending)))
    pool = None
    if workers > 1:
        # fork: the workers inherit the imported modules (a fresh interpreter needs ~8 s to import
        # lerobot). Python 3.12 warns on any fork of a process with native threads (numpy's BLAS,
        # pyarrow's pools, ...); those libraries reinitialise after fork, and the workers use no
        # torch ops. A process pool executor (unlike multiprocessing.Pool) reports a worker that
        # died (e.g. killed for memory) as an error instead of waiting for it forever.
        with warnings.catch_warnings():
            warnings.filterwarnings(
                "ignore", message=r".*use of fork\(\) may lead to deadlocks", category=DeprecationWarning
            )
            pool = ProcessPoolExecutor(
                workers,
                mp_context=multiprocessing.get_context("fork"),
                initializer=_init_worker,
                initargs=(plan, str(staging.root), True),
            )
            futures = [pool.submit(_record_task, episode) for episode in pending]
    progress = tqdm(total=total, initial=len(done), desc="recording", unit="ep", dynamic_ncols=True)
    try:
        if executor.on_ray:
            initargs = (plan, str(staging.root.resolve()), False)
            run_on_ray(
                _record_task, pending, _init_worker, initargs, executor, lambda _, info: finished(info), _episode_name
            )
        elif pool is None:
            _init_worker(plan, str(staging.root), in_pool=False)
            for episode in pending:
                finished(_record_task(episode))
        else:
            try:
                for future in as_completed(futures):
                    finished(future.result())
            except BrokenProcessPool:
                raise StoppedError(
                    "a recording worker process died (killed, or out of memory; fewer --workers need less)"
                ) from None
    except BaseException:
        if pool is not None:
            # Ctrl-C or an error: queued episodes are cancelled, the ones in progress are finished
            # and kept (the workers ignore SIGINT); a second Ctrl-C stops them at once.
            try:
                pool.shutdown(wait=True, cancel_futures=True)
            except BaseException:
                for process in list(getattr(pool, "_processes", {}).values()):
                    process.kill()
                raise
        raise
    finally:
        progress.close()
    if pool is not None:
        pool.shutdown(wait=True)
    return {"frames": frames, "episodes": recorded, "seconds": time.perf_counter() - started}


def _episode_name(episode: dict[str, Any]) -> str:
    return f"episode {episode['plan_index']} ({episode['town']} {episode['route']}, seed {episode['seed']})"
