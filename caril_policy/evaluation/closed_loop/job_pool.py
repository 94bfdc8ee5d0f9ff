"""The closed loop's arm x run jobs, in this process or in a pool of worker processes.

A job is one arm on every condition for one training run (:func:`run_arm`). Most of a job's time is
single-threaded (env stepping, the route metrics), so two workers use two cores where one process
leaves one idle. Workers are spawned (fresh interpreters: torch ops after ``fork`` are not safe) and
run torch on one thread each; every trial draws only from its own streams, so the results are the
same whatever the number of workers (tested). With ``--executor ray`` the same jobs run as Ray tasks
(:mod:`caril_policy.executor`), with the same results.
"""

from __future__ import annotations

import pickle
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from caril_policy.cli_support import StoppedError
from caril_policy.evaluation.closed_loop.arms import ArmContext
from caril_policy.evaluation.closed_loop.experiment import Protocol, run_arm
from caril_policy.executor import LOCAL, Executor, kill_hook, run_on_ray


@dataclass(frozen=True)
class Job:
    """One arm driven by one training run's context (``source``), logged as run ``(index, run)``."""

    index: int
    run: str
    arm: str
    source: str
    keep: bool  # keep the trials for the figures


_STATE: dict = {}  # a worker's contexts, protocol, checkpoint label and logs directory


def _init_worker(contexts: dict[str, ArmContext], protocol: Protocol, label: str, logs_dir: Path) -> None:
    _STATE.update(contexts=contexts, protocol=protocol, label=label, logs_dir=logs_dir)


def _init_pool_worker(pickled_contexts: bytes, protocol: Protocol, label: str, logs_dir: Path) -> None:
    import torch

    torch.set_num_threads(1)  # the workers share the cores
    _init_worker(pickle.loads(pickled_contexts), protocol, label, logs_dir)


def _run_job(job: Job):
    context, state = _STATE["contexts"][job.source], _STATE
    return run_arm(
        (job.index, job.run), state["label"], job.arm, context, state["protocol"], state["logs_dir"], job.keep
    )


def _run_pool_job(position: int, job: Job):
    kill_hook(position)
    return _run_job(job)


def run_jobs(
    jobs: list[Job],
    contexts: dict[str, ArmContext],
    protocol: Protocol,
    label: str,
    logs_dir: Path,
    workers: int,
    finished: Callable[[Job, tuple], None],
    executor: Executor = LOCAL,
) -> list:
    """Each job's :func:`run_arm` result, in the order of ``jobs``; ``finished(job, result)`` is called as each
    finishes.
    ``workers`` > 1 runs them in that many spawned processes (the contexts are sent to each once), and an
    ``executor`` on Ray as Ray tasks; the first job that fails stops the rest and raises its error (a
    :class:`StoppedError` for a local worker that died)."""
    if executor.on_ray:
        initargs = (pickle.dumps(contexts), protocol, label, logs_dir.resolve())  # a path any worker can use

        def describe(job: Job) -> str:
            return f"the {job.arm} arm of run {job.run} (checkpoint {label})"

        return run_on_ray(_run_job, jobs, _init_pool_worker, initargs, executor, finished, describe)
    workers = max(1, min(workers, len(jobs)))
    if workers == 1:
        _init_worker(contexts, protocol, label, logs_dir)
        results = []
        for job in jobs:
            results.append(_run_job(job))
            finished(job, results[-1])
        return results
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    executor = ProcessPoolExecutor(
        workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_pool_worker,
        # Plain pickle: multiprocessing's own would share every tensor through a file descriptor.
        initargs=(pickle.dumps(contexts), protocol, label, logs_dir),
    )
    done = 0
    try:
        futures = {executor.submit(_run_pool_job, position, job): position for position, job in enumerate(jobs)}
        results = [None] * len(jobs)
        for future in as_completed(futures):
            position = futures[future]
            results[position] = future.result()
            done += 1
            finished(jobs[position], results[position])
        return results
    except BrokenProcessPool:
        raise StoppedError(
            f"an evaluation worker process died (killed, or out of memory; fewer --workers need less) after {done} of "
            f"{len(jobs)} arm x run jobs"
        ) from None
    finally:
        executor.shutdown(wait=True, cancel_futures=True)
