"""The closed loop's arm x run jobs, in this process or in a pool of worker processes.

A job is one arm on every condition for one training run (:func:`run_arm`). Most of a job's time is
single-threaded (env stepping, the route metrics), so two workers use two cores where one process
leaves one idle. Workers are spawned (fresh interpreters: torch ops after ``fork`` are not safe) and
run torch on one thread each; every trial draws only from its own streams, so the results are the
same whatever the number of workers (tested).
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path

from caril_policy.evaluation.closed_loop.arms import ArmContext
from caril_policy.evaluation.closed_loop.experiment import Protocol, run_arm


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


def run_jobs(
    jobs: list[Job],
    contexts: dict[str, ArmContext],
    protocol: Protocol,
    label: str,
    logs_dir: Path,
    workers: int,
    progress,
) -> list:
    """Each job's :func:`run_arm` result, in the order of ``jobs``; ``progress()`` is called as each finishes.
    ``workers`` > 1 runs them in that many spawned processes (the contexts are sent to each once); the
    first job that fails stops the rest and raises its error."""
    workers = max(1, min(workers, len(jobs)))
    if workers == 1:
        _init_worker(contexts, protocol, label, logs_dir)
        results = []
        for job in jobs:
            results.append(_run_job(job))
            progress()
        return results
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    executor = ProcessPoolExecutor(
        workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_pool_worker,
        # Plain pickle: multiprocessing's own would share every tensor through a file descriptor.
        initargs=(pickle.dumps(contexts), protocol, label, logs_dir),
    )
    try:
        futures = {executor.submit(_run_job, job): position for position, job in enumerate(jobs)}
        results = [None] * len(jobs)
        for future in as_completed(futures):
            results[futures[future]] = future.result()
            progress()
        return results
    finally:
        executor.shutdown(wait=True, cancel_futures=True)
