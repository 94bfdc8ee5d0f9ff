"""``meta/caril.json``: what CARIL records beside a LeRobotDataset, read by the policy and the data layer.

LeRobot's ``info.json`` drops unknown keys, while everything under ``meta/`` travels with the dataset to
and from the Hub, so CARIL's own record of a dataset lives in ``meta/caril.json``. The policy reads its
top-level ``steering_scale`` (float, action units -> model units) and ``steering_range_rad`` (float, the
steering angle of action +-1); ``caril-collect`` and ``caril-prepare`` write those and how they were
chosen, the collection settings and the label statistics (see :mod:`caril_policy.data.metadata`).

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
    for key in POLICY_KEYS:
        value = meta.get(key) if isinstance(meta, dict) else None
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise BrokenFileError(f"{path}: '{key}' must be a positive number, got {value!r}; {remedy}")
    return meta


def write_caril_metadata(root: str | Path, meta: dict[str, Any]) -> Path:
    """Write ``meta`` to ``<root>/meta/caril.json`` atomically (a reader never sees half a file)."""
    for key in POLICY_KEYS:
        if key not in meta:
            raise ValueError(f"CARIL metadata needs '{key}'")
    path = caril_metadata_path(root)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(to_jsonable(meta), indent=2) + "\n")
    return path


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
