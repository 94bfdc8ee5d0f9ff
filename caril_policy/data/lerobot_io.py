"""Plain helpers around LeRobot datasets on disk: completeness checks, safe deletion and column reads.

(CARIL's changes to LeRobot's own code live in :mod:`caril_policy.lerobot_patches`.)
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

# ----------------------------------------------------------------------------------------------
# checks


def dataset_problem(root: Path, missing_ok: bool = False) -> str | None:
    """Why ``root`` is not a complete local LeRobotDataset v3 (``None`` when it is one).

    Checks the files LeRobot needs to load it without the Hub: ``meta/info.json`` (version 3.x),
    ``meta/tasks.parquet``, the episode metadata and every data (and video) file it references, and that each
    data file is a readable parquet file (a truncated one has no footer). ``missing_ok``: data or video files
    that are absent are no problem (LeRobot downloads them into an explicit root); damaged ones still are.
    """
    import pyarrow.parquet as pq

    root = Path(root)
    if not root.exists():
        return f"{root} does not exist"
    if not root.is_dir():
        return f"{root} is a file, not a dataset directory"
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        return f"{root} is not a LeRobot dataset (no meta/info.json)"
    try:
        info = json.loads(info_path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        return f"{info_path} is unreadable: {error}"
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3."):
        return f"{root} is a LeRobot dataset of version {version or '?'}; version v3.x is needed"
    if info.get("total_episodes", 0) <= 0:
        return f"{root} holds no episodes"
    if not (root / "meta" / "tasks.parquet").is_file():
        return f"{root} has no meta/tasks.parquet"
    episode_files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not episode_files:
        return f"{root} has no episode metadata (meta/episodes/*/*.parquet)"
    try:
        columns = ["episode_index", "data/chunk_index", "data/file_index"]
        video_keys = [k for k, ft in info.get("features", {}).items() if ft.get("dtype") == "video"]
        for key in video_keys:
            columns += [f"videos/{key}/chunk_index", f"videos/{key}/file_index"]
        table = pq.read_table(episode_files, columns=columns)
    except Exception as error:  # pyarrow raises several types for truncated files
        return f"{root}: episode metadata is unreadable ({error})"
    if table.num_rows != info["total_episodes"]:
        return f"{root}: info.json counts {info['total_episodes']} episodes, meta/episodes holds {table.num_rows}"
    data_files = {
        info["data_path"].format(chunk_index=c, file_index=f)
        for c, f in zip(
            table.column("data/chunk_index").to_pylist(),
            table.column("data/file_index").to_pylist(),
            strict=True,
        )
    }
    for key in video_keys:
        data_files |= {
            info["video_path"].format(video_key=key, chunk_index=c, file_index=f)
            for c, f in zip(
                table.column(f"videos/{key}/chunk_index").to_pylist(),
                table.column(f"videos/{key}/file_index").to_pylist(),
                strict=True,
            )
        }
    missing = sorted(p for p in data_files if not (root / p).is_file())
    if missing and not missing_ok:
        return f"{root} is incomplete: {len(missing)} data file(s) missing, e.g. {missing[0]}"
    for path in sorted(set(data_files) - set(missing)):
        if path.endswith(".parquet"):
            try:
                pq.read_metadata(root / path)
            except Exception as error:  # pyarrow raises several types for truncated files
                return f"{root / path} is damaged ({error}); copy or download the dataset again"
    return None


def looks_like_dataset_dir(path: Path) -> bool:
    """True for a directory LeRobot wrote (it has ``meta/info.json``): safe to replace on --overwrite."""
    return (Path(path) / "meta" / "info.json").is_file()


def remove_dataset_dir(path: Path) -> None:
    """Delete a dataset directory, refusing anything that does not look like one (or is not empty)."""
    path = Path(path)
    if not path.exists():
        return
    if path.is_dir() and (looks_like_dataset_dir(path) or not any(path.iterdir())):
        shutil.rmtree(path)
        return
    raise ValueError(f"refusing to delete {path}: it is not a LeRobot dataset directory")


# ----------------------------------------------------------------------------------------------
# reads


def data_files(root: Path) -> list[Path]:
    return sorted((Path(root) / "data").glob("*/*.parquet"))


def read_columns(root: Path, columns: Sequence[str]) -> dict[str, np.ndarray]:
    """Non-image columns of a dataset's parquet files as numpy arrays, in ``index`` order.

    Reads only the requested columns (no image bytes), so it is cheap even for large datasets.
    """
    import pyarrow.parquet as pq

    files = data_files(root)
    if not files:
        raise FileNotFoundError(f"{root} has no data files")
    wanted = list(dict.fromkeys([*columns, "index"]))
    table = pq.read_table(files, columns=wanted)
    order = np.argsort(table.column("index").to_numpy(), kind="stable")
    out = {}
    for name in columns:
        column = table.column(name)
        try:
            values = column.to_numpy()
        except Exception:
            values = np.asarray(column.to_pylist())
        if values.dtype == object:
            values = np.asarray(column.to_pylist())
        out[name] = values[order]
    return out
