"""The finished closed-loop jobs of a caril-eval that did not finish, kept for its rerun: ``<output>.jobs/``.

Each arm x run job (:class:`~caril_policy.evaluation.closed_loop.job_pool.Job`) is stored as it finishes, in an
entry named by a hash of everything its result depends on: the plan (all of it but ``--workers``,
``--executor``, ``--ray-address`` and ``--output``), the size and modification time of every file of the
checkpoints and datasets it names, the source code of this package, the checkpoint label and the job. An entry
holds the job's result (metric rows, per-step scores, the trials kept for the figures: a pickle this command
wrote) and a copy of its trial logs. A rerun of the same command reuses the entries whose hash it computes
again, removes the others, runs only the missing jobs and copies the kept logs back, so its output is byte for
byte that of an uninterrupted run. The directory is beside ``<output>.partial`` (which a failed run removes) and
is removed once the output is in place.
"""

from __future__ import annotations

import dataclasses
import hashlib
import pickle
import shutil
from pathlib import Path

import caril_policy
from caril_policy.evaluation.closed_loop.job_pool import Job
from caril_policy.evaluation.plan import EvalPlan
from caril_policy.executor import LOCAL

SUFFIX = ".jobs"
RESULT = "result.pickle"
WRITING = ".writing"  # an entry being stored: it only gets its name when complete


def cache_dir_for(output: Path) -> Path:
    return output.with_name(output.name + SUFFIX)


class JobCache:
    """The kept jobs of ``plan``'s run (entries of other plans are not reused)."""

    def __init__(self, plan: EvalPlan):
        self.root = cache_dir_for(plan.output)
        self._plan = _plan_digest(plan)

    def key(self, label: str, job: Job) -> str:
        return hashlib.sha256(f"{self._plan}|{label}|{job!r}".encode()).hexdigest()[:32]

    def keep_only(self, keys: set[str]) -> None:
        """Remove every entry but ``keys`` (another plan's, a half-stored one)."""
        for entry in self.root.iterdir() if self.root.is_dir() else ():
            if entry.name not in keys:
                shutil.rmtree(entry) if entry.is_dir() else entry.unlink()

    def load(self, key: str, output: Path):
        """The stored result of ``key`` with its trial logs copied under ``output``, or None if there is none."""
        entry = self.root / key
        if not (entry / RESULT).is_file():
            return None
        if (entry / "trials").is_dir():
            shutil.copytree(entry / "trials", output / "trials", dirs_exist_ok=True)
        with (entry / RESULT).open("rb") as file:
            return pickle.load(file)

    def store(self, key: str, result, output: Path) -> None:
        """Keep ``result`` (:func:`run_arm`'s) and the trial logs its rows name under ``output``."""
        staging = self.root / (key + WRITING)
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        for row in result[0]:
            target = staging / row["log"]
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(output / row["log"], target)
        with (staging / RESULT).open("wb") as file:
            pickle.dump(result, file, protocol=pickle.HIGHEST_PROTOCOL)
        staging.rename(self.root / key)

    def count(self) -> int:
        return sum(1 for entry in self.root.iterdir() if (entry / RESULT).is_file()) if self.root.is_dir() else 0

    def remove(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)


def _plan_digest(plan: EvalPlan) -> str:
    what = dataclasses.replace(plan, workers=1, executor=LOCAL, output=Path())
    read = [
        *(path for run in (*plan.runs.values(), *plan.baselines.values()) for path in run.values()),
        plan.test_root,
        plan.val_root,
        *plan.offline_sets.values(),
    ]
    digest = hashlib.sha256(repr(what).encode())
    for root in (Path(path) for path in read if path is not None):
        for file in sorted(root.rglob("*")) if root.is_dir() else [root]:
            if file.is_file():
                status = file.stat()
                digest.update(f"{file}:{status.st_size}:{status.st_mtime_ns}\n".encode())
    package = Path(caril_policy.__file__).parent
    for source in sorted(package.rglob("*.py")):
        digest.update(source.read_bytes())
    return digest.hexdigest()
