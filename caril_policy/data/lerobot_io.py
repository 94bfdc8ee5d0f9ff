"""Small helpers around LeRobot's dataset machinery: checks, column reads and three speed fixes.

Speed fixes (measured on 64x64 image datasets, 2 CPU cores, lerobot 0.6.1; see also
:func:`cache_task_index`):

* :func:`lerobot_speedups` (1): LeRobot's ``io_utils.embed_images`` runs
  ``datasets.Dataset.map(embed_table_storage, batched=False)``, i.e. one Python call (and one
  ``Features`` <-> Arrow schema round trip) per ROW: ~2.3 ms per frame, whatever the image size.
  ``save_episode`` pays it for every recorded frame and ``aggregate_datasets`` pays it for every
  row it rewrites (it re-reads and re-embeds the whole destination file at each appended source
  file). The same call with ``batched=True`` produces the same Arrow table (tested) at a small
  fraction of the cost.
* :func:`lerobot_speedups` (2): ``datasets.Features.__init__`` is quadratic in the number of
  columns (see :func:`_features_init_linear`); LeRobot's per-episode metadata has ~130 columns, so
  every ``LeRobotDatasetMetadata`` load (one per source dataset in ``aggregate_datasets``) took
  ~0.3-0.4 s, 5x what the same load takes with a linear build.
  The context manager swaps both functions in and puts the originals back on exit; nothing else in
  LeRobot or ``datasets`` is changed.
* :func:`hf_datasets_cache`: ``datasets.Dataset.from_parquet`` (used by LeRobot to load data and
  episode metadata) copies every parquet file it reads into an Arrow cache under
  ``~/.cache/huggingface/datasets``. For throw-away shards that cache is pure waste; the context
  manager points it at a directory that is deleted with the shards.
"""

from __future__ import annotations

import contextlib
import json
import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path

import datasets
import datasets.config
import datasets.features.features as _features_module
import numpy as np
import pyarrow.parquet as pq
from datasets.table import embed_table_storage

EMBED_BATCH_SIZE = 256


def _embed_images_batched(dataset: datasets.Dataset) -> datasets.Dataset:
    """``lerobot.datasets.io_utils.embed_images`` with ``batched=True`` (same output table)."""
    fmt = dataset.format
    dataset = dataset.with_format("arrow")
    dataset = dataset.map(embed_table_storage, batched=True, batch_size=EMBED_BATCH_SIZE)
    return dataset.with_format(**fmt)


def _features_init_linear(*args, **kwargs):
    """``datasets.Features.__init__`` with the decodable-columns table computed once, not per column.

    The original assigns every column through ``__setitem__``, which ``keep_features_dicts_synced``
    follows with a full ``require_decoding`` pass over ALL columns: quadratic in the number of
    columns. LeRobot's episode metadata has ~10 stats columns per feature (~130 here), so each
    ``LeRobotDatasetMetadata`` load spent ~0.3 s in it. Same resulting object, built in one pass.
    """
    self, *args = args
    dict.__init__(self, *args, **kwargs)

    def _check_old_list(feature):  # backward compatibility with datasets<4: [feature] -> List(feature)
        if isinstance(feature, list):
            return _features_module.List(_features_module._visit(feature[0], _check_old_list))
        return feature

    for column_name, feature in list(dict.items(self)):
        dict.__setitem__(self, column_name, _features_module._visit(feature, _check_old_list))
    self._column_requires_decoding = {
        col: _features_module.require_decoding(feature) for col, feature in dict.items(self)
    }


@contextlib.contextmanager
def lerobot_speedups() -> Iterator[None]:
    """Within the block, LeRobot embeds PNG bytes into parquet in batches instead of row by row and
    ``datasets.Features`` are built in linear time; both give the same results (tested), faster."""
    import lerobot.datasets.dataset_writer as dataset_writer
    import lerobot.datasets.io_utils as io_utils

    originals = (dataset_writer.embed_images, io_utils.embed_images, _features_module.Features.__init__)
    dataset_writer.embed_images = _embed_images_batched
    io_utils.embed_images = _embed_images_batched
    # Only for the datasets layout the linear build reproduces (checked: datasets 4.x).
    if all(hasattr(_features_module, name) for name in ("_visit", "List", "require_decoding")):
        _features_module.Features.__init__ = _features_init_linear
    try:
        yield
    finally:
        dataset_writer.embed_images, io_utils.embed_images, _features_module.Features.__init__ = originals


@contextlib.contextmanager
def quiet_datasets() -> Iterator[None]:
    """Within the block, ``datasets`` shows no progress bars (LeRobot's own bars stay).

    LeRobot's ``SuppressProgressBars`` (around every parquet load) re-enables them on exit, so its
    ``enable_progress_bar`` is made a no-op for the duration of the block.
    """
    import datasets.utils.logging as datasets_logging

    bars = datasets.is_progress_bar_enabled()
    enable = datasets_logging.enable_progress_bar
    datasets.disable_progress_bars()
    datasets_logging.enable_progress_bar = lambda: None
    try:
        yield
    finally:
        datasets_logging.enable_progress_bar = enable
        if bars:
            datasets.enable_progress_bars()


@contextlib.contextmanager
def hf_datasets_cache(path: Path) -> Iterator[Path]:
    """Within the block, ``datasets`` writes its Arrow cache under ``path`` (removed on exit)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    original = datasets.config.HF_DATASETS_CACHE
    datasets.config.HF_DATASETS_CACHE = path
    try:
        with quiet_datasets():
            yield path
    finally:
        datasets.config.HF_DATASETS_CACHE = original
        shutil.rmtree(path, ignore_errors=True)


def cache_task_index(meta) -> None:
    """Memoise ``meta.get_task_index`` on this metadata instance.

    ``DatasetWriter.save_episode`` looks the task of every FRAME up in a pandas DataFrame
    (``tasks.loc[task]``, ~0.35 ms a call: more than a 64x64 env step). A task's index never
    changes once assigned, so known answers are cached; unknown tasks (``None``) are not.
    """
    lookup = meta.get_task_index
    known: dict[str, int] = {}

    def get_task_index(task: str) -> int | None:
        index = known.get(task)
        if index is None:
            index = lookup(task)
            if index is not None:
                known[task] = index
        return index

    meta.get_task_index = get_task_index


# ----------------------------------------------------------------------------------------------
# checks


def dataset_problem(root: Path) -> str | None:
    """Why ``root`` is not a complete local LeRobotDataset v3 (``None`` when it is one).

    Checks the files LeRobot needs to load it without the Hub: ``meta/info.json`` (version 3.x),
    ``meta/tasks.parquet``, the episode metadata and every data (and video) file it references.
    """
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
    if missing:
        return f"{root} is incomplete: {len(missing)} data file(s) missing, e.g. {missing[0]}"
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
