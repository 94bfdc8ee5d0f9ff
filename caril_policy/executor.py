"""Where a command's independent jobs run: its embedded local pool (the default) or a Ray cluster.

A command describes its jobs once, as a ``ProcessPoolExecutor`` would take them: a function of one
item, and an initializer with the arguments every job shares. ``--executor local`` keeps the command's
own pool (no new dependency); ``--executor ray`` runs each item as a Ray task through :func:`run_on_ray`:
the shared arguments go into Ray's object store once, each worker process runs the initializer once
per run, and the results come back in the order of the items whichever worker finished first, so
the outputs are the same whichever executor ran them. A task whose worker died (a killed process, a
lost node) is run again by Ray up to :data:`MAX_RETRIES` times, then reported with the job it was
running; an error raised by the job itself is raised as it is, with the job named in a note.

``--ray-address auto`` joins the cluster this machine is part of (``ray start``), ``host:port`` the one
whose head is there; without it a Ray is started on this machine for the run. The command's
``CARIL_*`` environment variables go to its workers (see docs/ray.md).
"""

from __future__ import annotations

import importlib.util
import os
import signal
import socket
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from caril_policy.cli_support import StoppedError, UsageError

EXECUTORS = ("local", "ray")
INSTALL = 'pip install "lerobot_policy_caril[ray]"'
MAX_RETRIES = 2  # runs of a task after its worker died, before the job is reported as failed
TEST_KILL_ENV = "CARIL_TEST_KILL_WORKER"


@dataclass(frozen=True)
class Executor:
    """``kind`` "local" (the command's own pool) or "ray" (at ``address``: "auto", "host:port", or
    None for a Ray started on this machine for the run)."""

    kind: str = "local"
    address: str | None = None

    @property
    def on_ray(self) -> bool:
        return self.kind == "ray"

    def describe(self, workers: int) -> str:
        if not self.on_ray:
            return f"{workers} worker(s)"
        return "Ray " + (f"at {self.address}" if self.address else "on this machine")


LOCAL = Executor()  # the default: each command's own pool


class WorkerLostError(StoppedError):
    """A job's Ray worker died on every try (its message names the job; each command adds what to do)."""


def add_executor_arguments(parser) -> None:
    group = parser.add_argument_group("where the jobs run (docs/ray.md)")
    group.add_argument(
        "--executor",
        choices=EXECUTORS,
        default="local",
        help=f"local: this machine's process pool (--workers); ray: Ray tasks, one CPU each (needs {INSTALL})",
    )
    group.add_argument(
        "--ray-address",
        default=None,
        help="with --executor ray: 'auto' (the cluster this machine joined with ray start) or the head's "
        "host:port; default: a Ray started on this machine for the run",
    )


def executor_from_args(args) -> Executor:
    """The executor the command line asks for (``--executor``, ``--ray-address``)."""
    return make_executor(args.executor, args.ray_address)


def make_executor(name: str, ray_address: str | None) -> Executor:
    """The executor ``name`` at ``ray_address``, refused before any work if it cannot run."""
    if ray_address is not None and name != "ray":
        raise UsageError("--ray-address needs --executor ray")
    if name == "ray" and not ray_installed():
        raise UsageError(f"--executor ray needs Ray, which is not installed here: {INSTALL}")
    return Executor(name, ray_address)


def ray_installed() -> bool:
    try:
        return importlib.util.find_spec("ray") is not None
    except ValueError:  # sys.modules["ray"] is None: imports of it are blocked
        return False


def connect(executor: Executor) -> None:
    """Connect this process to Ray if ``executor`` runs there and it is not connected yet: the commands call
    it last in their validation, so that a cluster that cannot be reached is refused before any work. The
    connection lasts until the process ends (Ray closes it then, and stops a Ray it started for the run)."""
    if not executor.on_ray:
        return
    import ray

    if ray.is_initialized():
        return
    if executor.address is not None:
        problem = _unreachable(executor.address)
        if problem:
            raise UsageError(f"--ray-address {executor.address}: {problem}; start a cluster with `ray start --head`")
    forwarded = {name: value for name, value in os.environ.items() if name.startswith("CARIL_")}
    local = {"include_dashboard": False} if executor.address is None else {}
    ray.init(address=executor.address, runtime_env={"env_vars": forwarded} if forwarded else None, **local)


def _unreachable(address: str) -> str | None:
    """Why the cluster at ``address`` cannot be reached, or None (Ray itself would wait minutes for it)."""
    from ray._private.services import canonicalize_bootstrap_address

    try:
        resolved = canonicalize_bootstrap_address(address)  # "auto": the cluster this machine joined
    except (ConnectionError, ValueError) as error:
        return str(error).strip().splitlines()[0]
    host, _, port = (resolved or "").rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except (OSError, ValueError) as error:
        return f"no Ray cluster answers at {resolved} ({getattr(error, 'strerror', None) or error})"
    return None


_INITIALIZED: dict = {}  # a Ray worker process's: the run whose initializer it ran


def _run_task(function: Callable, initializer: Callable, shared: list, position: int, item):
    """In a Ray worker: ``initializer(*initargs)`` once per run (``shared`` holds the arguments' object
    reference, in a list so that Ray does not fetch them for every task), then ``function(item)``."""
    import ray

    kill_hook(position)
    run = shared[0].hex()
    if _INITIALIZED.get("run") != run:
        initializer(*ray.get(shared[0]))
        _INITIALIZED["run"] = run
    return function(item)


def kill_hook(position: int) -> None:
    """Test hook ``CARIL_TEST_KILL_WORKER=<position>:<tries>:<directory>``: the worker (Ray's, or one of caril-eval's
    local pool; caril-collect's local pool calls it with the episode's plan index) that starts the job at
    ``position`` SIGKILLs itself on its first ``tries`` tries (counted by files in ``directory``)."""
    value = os.environ.get(TEST_KILL_ENV)
    if not value:
        return
    target, tries, directory = value.split(":", 2)
    if int(target) == position:
        os.makedirs(directory, exist_ok=True)
        done = len(os.listdir(directory))
        if done < int(tries):
            open(os.path.join(directory, f"try-{done}"), "w").close()
            os.kill(os.getpid(), signal.SIGKILL)


def run_on_ray(
    function: Callable,
    items: Sequence,
    initializer: Callable,
    initargs: tuple,
    executor: Executor,
    on_result: Callable,
    describe: Callable[[object], str],
) -> list:
    """``function(item)`` for every item as a Ray task (one CPU each), after ``initializer(*initargs)`` in
    its worker; the results in the order of ``items``. ``on_result(item, result)`` is called as each
    finishes. The first job that fails stops the rest (Ray cancels them: queued ones do not start, running
    ones are interrupted) and is raised, named by ``describe(item)``."""
    import ray

    connect(executor)
    task = ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(_run_task)
    shared = [ray.put(initargs)]
    pending = {task.remote(function, initializer, shared, i, item): i for i, item in enumerate(items)}
    results = [None] * len(items)
    try:
        while pending:
            (ready,), _ = ray.wait(list(pending), num_returns=1)
            position = pending.pop(ready)
            results[position] = _result(ready, describe(items[position]))
            on_result(items[position], results[position])
    finally:
        for ref in pending:
            ray.cancel(ref)
    return results


def _result(ref, job: str):
    import ray

    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as error:  # raised by the job: its own error (the remote traceback as cause)
        cause = error.cause if isinstance(error.cause, Exception) else error
        cause.add_note(f"while running {job} on Ray")
        raise cause from (error if cause is not error else None)
    except ray.exceptions.RayError as error:
        raise WorkerLostError(
            f"{job}: its Ray worker was lost {MAX_RETRIES + 1} times ({type(error).__name__}: "
            f"{str(error).strip().splitlines()[0]})"
        ) from error
