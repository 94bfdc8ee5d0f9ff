"""Crash-safe recording: one finalized LeRobotDataset per episode in a staging directory.

LeRobot keeps a parquet writer open until ``finalize()`` and a parquet file without its footer is
unreadable, so a process killed mid-recording loses its open file. Here every episode is written as
its own small LeRobotDataset under ``<staging>/tmp/``, finalized, and only then renamed into
``<staging>/shards/episode-<plan index>`` (a rename is atomic on one file system). So:

* whatever kills the run (Ctrl-C, an exception, ``kill -9``, a power cut after the rename), every
  directory under ``shards/`` is a complete, loadable LeRobotDataset of one finished episode;
* a hard kill loses at most the episodes in progress (one per worker); they sit in ``tmp/`` and
  are removed when the run is resumed. On Ctrl-C the workers (which ignore SIGINT) finish the
  episodes already handed to them, the queued ones are cancelled, and the run exits with 130; a
  second Ctrl-C stops the workers at once;
* ``plan.json`` (written before any episode) fixes the whole collection: settings, the resolved
  steering range and every episode's seed; ``--resume`` checks the new command against it and
  records only the episodes whose shard is missing;
* the final step aggregates the shards in plan order (LeRobot's ``aggregate_datasets``) into
  ``<staging>/aggregate``, writes ``meta/caril.json`` there, renames it to the output and then
  deletes the staging directory. An interruption during that step leaves the shards intact and a
  resume simply redoes it.

Layout::

    <output>.collecting/
        plan.json
        shards/episode-000000/   meta/ data/ caril_shard.json   (finished episodes)
        tmp/episode-000007-<pid>/                               (in progress, discarded)
        aggregate/                                              (final step, discarded until renamed)
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

from caril_policy.data.lerobot_io import dataset_problem
from caril_policy.json_values import to_jsonable

PLAN_FILE = "plan.json"
SHARD_INFO_FILE = "caril_shard.json"
PLAN_FORMAT = "caril-collect-plan/1"


def staging_dir_for(output: Path) -> Path:
    """The staging directory of ``output``: a sibling named ``<output name>.collecting``."""
    output = Path(output)
    return output.parent / f"{output.name}.collecting"


def shard_name(plan_index: int) -> str:
    return f"episode-{plan_index:06d}"


class Staging:
    def __init__(self, root: Path):
        self.root = Path(root)

    @property
    def plan_path(self) -> Path:
        return self.root / PLAN_FILE

    @property
    def shards(self) -> Path:
        return self.root / "shards"

    @property
    def tmp(self) -> Path:
        return self.root / "tmp"

    @property
    def aggregate(self) -> Path:
        return self.root / "aggregate"

    @property
    def hf_cache(self) -> Path:
        return self.root / "hf_cache"

    def exists(self) -> bool:
        return self.plan_path.is_file()

    def create(self, plan: dict[str, Any]) -> None:
        self.root.mkdir(parents=True, exist_ok=False)
        self.shards.mkdir()
        self.tmp.mkdir()
        write_json_atomic(self.plan_path, {"format": PLAN_FORMAT, **plan})

    def read_plan(self) -> dict[str, Any]:
        with open(self.plan_path) as f:
            return json.load(f)

    def clean_for_resume(self) -> None:
        """Drop what an interrupted run left unfinished: in-progress episodes and a partial aggregate."""
        for path in (self.tmp, self.aggregate, self.hf_cache):
            shutil.rmtree(path, ignore_errors=True)
        self.tmp.mkdir(exist_ok=True)
        self.shards.mkdir(exist_ok=True)

    def shard_path(self, plan_index: int) -> Path:
        return self.shards / shard_name(plan_index)

    def tmp_path(self, plan_index: int) -> Path:
        return self.tmp / f"{shard_name(plan_index)}-{os.getpid()}"

    def finished(self) -> dict[int, dict[str, Any]]:
        """``plan index -> shard info`` of every finished episode (complete shard directories only)."""
        done = {}
        if not self.shards.is_dir():
            return done
        for path in sorted(self.shards.iterdir()):
            info_path = path / SHARD_INFO_FILE
            if not info_path.is_file():
                continue
            with open(info_path) as f:
                info = json.load(f)
            if path.name == shard_name(info["plan_index"]):
                done[int(info["plan_index"])] = info
        return done

    def publish(self, tmp_root: Path, plan_index: int, info: dict[str, Any]) -> Path:
        """Make a finalized episode dataset a finished shard (atomic rename)."""
        write_json_atomic(tmp_root / SHARD_INFO_FILE, info)
        target = self.shard_path(plan_index)
        try:
            os.rename(tmp_root, target)
        except OSError:
            # Another process (an orphaned worker of a killed run) published it first: same seed,
            # same data; keep theirs.
            if not (target / SHARD_INFO_FILE).is_file():
                raise
            shutil.rmtree(tmp_root, ignore_errors=True)
        return target

    def remove(self) -> None:
        shutil.rmtree(self.root)


def write_json_atomic(path: Path, data: Any) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        json.dump(to_jsonable(data), f, indent=2)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def is_complete_collection(output: Path) -> bool:
    """A finished ``caril-collect`` output (its staging may survive a kill right after the rename)."""
    return dataset_problem(output) is None and (output / "meta" / "caril.json").is_file()
