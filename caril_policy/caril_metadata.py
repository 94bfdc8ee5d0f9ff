"""``meta/caril.json``: what CARIL records beside a LeRobotDataset, read by the policy and the data layer.

LeRobot's ``info.json`` drops unknown top-level keys, while everything under ``meta/`` travels with the
dataset to and from the Hub, so CARIL's own record of a dataset lives in ``meta/caril.json``. The policy
reads its top-level ``steering_scale`` (float, action units -> model units) and ``steering_range_rad``
(float, the steering angle of action +-1); ``caril-collect`` and ``caril-prepare`` write those and how they
were chosen, the collection settings and the label statistics (see :mod:`caril_policy.data.metadata`).

LeRobot's dataset tools (``lerobot-edit-dataset``: delete_episodes, split, merge, remove_feature,
convert_image_to_video, ...) write a new dataset without ``meta/caril.json``, but they copy every feature's
dict of ``meta/info.json``, ``info`` included. So :func:`write_caril_metadata` also writes what the policy
needs (:data:`RECORD_KEYS`) into the ``action`` feature, as ``features.action.info.caril``, and
:func:`read_dataset_record` reads it from there when ``meta/caril.json`` is gone: an edited copy trains
with its source's steering scale. A dataset CARIL recorded that has neither (written before the record
travelled, then edited) is refused by :func:`check_not_a_stripped_caril_dataset`, never trained with a
scale guessed from its statistics.

Light to import (no torch), so every command can use it.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

from caril_policy.cli_support import BrokenFileError
from caril_policy.json_values import to_jsonable

CARIL_META_FILE = "meta/caril.json"
CARIL_META_FORMAT = "caril-dataset/1"
POLICY_KEYS = ("steering_scale", "steering_range_rad")
# What travels inside meta/info.json (features.action.info.caril): what a policy and an evaluator read.
RECORD_KEYS = (*POLICY_KEYS, "steering_action", "world")
INFO_FILE = "meta/info.json"
# Columns and task strings only CARIL's recorders write (see caril_policy.data.metadata).
CARIL_COLUMN_PREFIXES = ("ground_truth.", "source.", "dagger.")
CARIL_TASK_PREFIX = "Drive along the lane | town="


def caril_metadata_path(root: str | Path) -> Path:
    return Path(root) / CARIL_META_FILE


def read_caril_metadata(root: str | Path) -> dict[str, Any]:
    """The ``meta/caril.json`` of the dataset at ``root``.

    Raises ``FileNotFoundError`` when the dataset has none and :class:`BrokenFileError` (a ``ValueError``)
    naming the file when it is not valid JSON or lacks the keys the policy needs (``steering_scale``,
    ``steering_range_rad``).
    """
    path = caril_metadata_path(root)
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: not a CARIL dataset (record one with caril-collect)")
    remedy = "restore it from the dataset's source, or write the dataset again (caril-collect, caril-prepare)"
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise BrokenFileError(f"{path} is not valid JSON ({error}); {remedy}") from None
    problem = _record_problem(meta)
    if problem:
        raise BrokenFileError(f"{path}: {problem}; {remedy}")
    return meta


def _record_problem(record) -> str | None:
    """What is wrong with the policy's values of a record: ``steering_scale`` a positive number,
    ``steering_range_rad`` one too, or ``null`` for an action that is no steering angle (a rover's angular
    velocity)."""
    for key in POLICY_KEYS:
        value = record.get(key) if isinstance(record, dict) else None
        if key == "steering_range_rad" and value is None and isinstance(record, dict) and key in record:
            continue
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            return f"'{key}' must be a positive number, got {value!r}"
    return None


def write_caril_metadata(root: str | Path, meta: dict[str, Any]) -> Path:
    """Write ``meta`` to ``<root>/meta/caril.json`` atomically (a reader never sees half a file), and its
    :data:`RECORD_KEYS` into the dataset's ``meta/info.json`` (when ``root`` holds a dataset with an ``action``
    feature), where LeRobot's dataset tools keep them."""
    for key in POLICY_KEYS:
        if key not in meta:
            raise ValueError(f"CARIL metadata needs '{key}'")
    path = caril_metadata_path(root)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_info_record(root, {key: meta[key] for key in RECORD_KEYS if key in POLICY_KEYS or meta.get(key) is not None})
    write_text_atomic(path, json.dumps(to_jsonable(meta), indent=2) + "\n")
    return path


def _write_info_record(root: str | Path, record: dict[str, Any]) -> None:
    info_path = Path(root) / INFO_FILE
    if not info_path.is_file():
        return
    info = json.loads(info_path.read_text())
    action = info.get("features", {}).get("action")
    if action is None:
        return
    action["info"] = {**(action.get("info") or {}), "caril": to_jsonable(record)}
    write_text_atomic(info_path, json.dumps(info, indent=4, ensure_ascii=False))


def info_record(root: str | Path) -> dict[str, Any] | None:
    """The record in ``meta/info.json`` (``features.action.info.caril``), ``None`` without one."""
    info_path = Path(root) / INFO_FILE
    if not info_path.is_file():
        return None
    try:
        info = json.loads(info_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise BrokenFileError(
            f"{info_path} is not valid JSON ({error}); restore it from the dataset's source"
        ) from None
    record = (((info.get("features") or {}).get("action") or {}).get("info") or {}).get("caril")
    if record is None:
        return None
    problem = _record_problem(record)
    if problem:
        raise BrokenFileError(
            f"{info_path}: features.action.info.caril: {problem}; restore the file from the dataset's source"
        )
    return record


def read_dataset_record(root: str | Path) -> dict[str, Any] | None:
    """What CARIL recorded of the dataset at ``root``: its ``meta/caril.json``, else the copy LeRobot's tools
    keep in ``meta/info.json`` (``{"steering_scale", "steering_range_rad", ...}``), else ``None``.

    Raises :class:`BrokenFileError` naming both files when they disagree on a :data:`RECORD_KEYS` value.
    """
    copy = info_record(root)
    if not caril_metadata_path(root).is_file():
        return None if copy is None else {**copy, "record_source": INFO_FILE}
    meta = read_caril_metadata(root)
    for key in RECORD_KEYS if copy is not None else ():
        if key in copy and to_jsonable(meta.get(key)) != copy[key]:
            raise BrokenFileError(
                f"{caril_metadata_path(root)} and {Path(root) / INFO_FILE} (features.action.info.caril) disagree on "
                f"'{key}' ({meta.get(key)!r} vs {copy[key]!r}); restore the dataset's meta/ from its source"
            )
    return meta


def check_not_a_stripped_caril_dataset(root: str | Path, alternative: str = "") -> None:
    """Refuse a dataset CARIL recorded (its columns or task strings say so) that holds no CARIL record.

    Such a dataset was edited by a tool that drops ``meta/caril.json`` and was written before the record
    travelled in ``meta/info.json``; its steering scale would otherwise be guessed from its statistics.
    ``alternative`` ends the message with another way out (e.g. a flag that sets the scale).
    """
    root = Path(root)
    try:
        features = json.loads((root / INFO_FILE).read_text()).get("features", {})
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return
    columns = sorted(key for key in features if key.startswith(CARIL_COLUMN_PREFIXES))
    tasks = _task_strings(root)
    if not columns and not any(task.startswith(CARIL_TASK_PREFIX) for task in tasks):
        return
    evidence = f"its columns {', '.join(columns[:3])}" if columns else "its caril-collect task strings"
    raise ValueError(
        f"{root} was recorded by CARIL ({evidence}) but holds no CARIL record: {CARIL_META_FILE} not found "
        "(LeRobot's dataset tools do not copy it) and meta/info.json has none; write it back from the dataset "
        f"it was made from with `python -m caril_policy.data.adopt {root} --source <original dataset>`"
        + (f", or {alternative}" if alternative else "")
    )


def _task_strings(root: Path) -> list[str]:
    path = root / "meta" / "tasks.parquet"
    if not path.is_file():
        return []
    import pyarrow.parquet as pq

    table = pq.read_table(path)  # LeRobot's task strings: the "task" column (pandas' index)
    names = table.column("task").to_pylist() if "task" in table.column_names else []
    return [str(name) for name in names]


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file: a reader (or a full disk) never leaves half a file."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
