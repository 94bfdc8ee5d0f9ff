"""Decoded frames in memory: a LeRobotDataset's items served from tensors instead of parquet, PNG, MP4.

Reading one frame of a LeRobotDataset costs ~0.3 ms on a laptop core (64x64 PNG; more from video),
most of it in the image decode and ``datasets``' row formatting: more than the training update of a
small CNN spends on the same frame. :class:`FrameCache` decodes every row ONCE (PNG with ``datasets``'
own decoder, in threads; video with LeRobot's ``decode_video_frames``, an episode at a time) into one
tensor per column, and :meth:`FrameCache.get_item` returns what LeRobot's ``DatasetReader.get_item``
returns for that row: the same keys, dtypes and values (checked on build), with LeRobot's image
transforms applied as LeRobot applies them.

Covered: image or video (not depth) cameras, numeric / bool columns and no ``delta_timestamps``
(single-frame policies such as CARIL). :func:`attach_frame_cache` leaves any other dataset, or one
whose frames do not fit the memory budget, to LeRobot's own reader.
"""

from __future__ import annotations

import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

BUDGET_ENV = "CARIL_FRAME_CACHE_GB"
DEFAULT_BUDGET_SHARE = 0.25  # of the memory available when the cache is built
_CHECK_ROWS = 3  # rows compared with LeRobot's own reader on build

log = logging.getLogger(__name__)


def memory_budget_bytes() -> int:
    """``$CARIL_FRAME_CACHE_GB`` (0 disables the cache), else a quarter of the available memory."""
    value = os.environ.get(BUDGET_ENV)
    if value is not None:
        return int(float(value) * 2**30)
    import psutil

    return int(psutil.virtual_memory().available * DEFAULT_BUDGET_SHARE)


class FrameCache:
    """Every row of a LeRobotDataset's reader as tensors: ``column -> (N, ...)``, cameras uint8 (N, C, H, W)."""

    def __init__(
        self,
        reader,
        columns: dict[str, torch.Tensor],
        images: dict[str, torch.Tensor],
        videos: dict[str, torch.Tensor],
        tasks: list[str],
    ):
        self._reader = reader
        self._columns = columns
        self._images = images
        self._videos = videos
        self._tasks = tasks
        self._float = torch.get_default_dtype()

    @property
    def nbytes(self) -> int:
        return sum(t.nbytes for part in (self._columns, self._images, self._videos) for t in part.values())

    def get_item(self, idx: int) -> dict:
        """``DatasetReader.get_item(idx)`` for the datasets this cache covers (see the module docstring)."""
        # PNG frames come as float in [0, 1] (LeRobot's ToTensor); video frames as LeRobot's decoder
        # returns them: uint8 when the dataset was opened with return_uint8 (as lerobot-train does).
        item = {key: frames[idx].to(self._float).div(255) for key, frames in self._images.items()}
        for key, frames in self._videos.items():
            item[key] = frames[idx] if self._reader._return_uint8 else frames[idx].to(self._float) / 255
        item.update((key, column[idx]) for key, column in self._columns.items())
        transforms = self._reader._image_transforms
        if transforms is not None:
            for key in (*self._images, *self._videos):
                item[key] = transforms(item[key])
        item["task"] = self._tasks[int(item["task_index"])]
        return item


def unsupported_reason(dataset) -> str | None:
    """Why :class:`FrameCache` cannot serve ``dataset`` (``None`` when it can)."""
    reader, meta = getattr(dataset, "reader", None), dataset.meta
    if reader is None or reader.hf_dataset is None:
        return "it is streamed or its rows are not loaded"
    if reader.delta_indices is not None:
        return "it reads several frames per item (delta_timestamps)"
    if meta.depth_keys:
        return "it has depth cameras"
    import datasets

    for key, feature in reader.hf_dataset.features.items():
        if isinstance(feature, datasets.Image):
            continue
        value = feature.feature if isinstance(feature, datasets.List) and feature.length > 0 else feature
        if not (isinstance(value, datasets.Value) and (_numeric(value.dtype) or value.dtype == "bool")):
            return f"column {key!r} is not numeric ({feature})"
    return None


def _numeric(dtype: str) -> bool:
    return dtype.startswith(("int", "uint", "float"))


def _column_tensor(column, feature) -> torch.Tensor:
    """One non-image column as LeRobot's ``torch.tensor(value)`` gives each row: floats in torch's default
    dtype, integers int64, booleans bool."""
    import datasets

    array = column.combine_chunks()
    if isinstance(feature, datasets.List):
        values = array.flatten().to_numpy(zero_copy_only=False).reshape(len(array), feature.length)
        dtype = feature.feature.dtype
    else:
        values = array.to_numpy(zero_copy_only=False)
        dtype = feature.dtype
    if dtype == "bool":
        return torch.tensor(values, dtype=torch.bool)
    if dtype.startswith("float"):
        return torch.tensor(values, dtype=torch.get_default_dtype())
    return torch.tensor(values, dtype=torch.int64)


def _decode_images(column, feature, threads: int) -> torch.Tensor:
    """Decode a column of encoded images with ``datasets``' decoder into uint8 (N, C, H, W)."""
    values = column.to_pylist()
    first = np.asarray(feature.decode_example(values[0]))
    if first.dtype != np.uint8 or first.ndim != 3:
        raise ValueError(f"expected 8-bit colour images, got {first.dtype} of shape {first.shape}")
    out = torch.empty((len(values), first.shape[2], first.shape[0], first.shape[1]), dtype=torch.uint8)

    def decode(span: range) -> None:
        for i in span:
            out[i] = torch.from_numpy(np.array(feature.decode_example(values[i]))).permute(2, 0, 1)

    step = max(1, -(-len(values) // threads))
    with ThreadPoolExecutor(threads) as pool:  # the PNG decoder releases the GIL
        list(pool.map(decode, [range(s, min(s + step, len(values))) for s in range(0, len(values), step)]))
    return out


def _decode_videos(dataset, key: str, table) -> torch.Tensor:
    """Every frame of a video camera with LeRobot's decoder, one episode per call, as uint8 (N, C, H, W)."""
    from lerobot.datasets.video_utils import decode_video_frames

    reader, meta = dataset.reader, dataset.meta
    height, width, channels = meta.features[key]["shape"]
    episodes = table.column("episode_index").to_numpy()
    timestamps = table.column("timestamp").to_numpy()
    out = torch.empty((len(episodes), channels, height, width), dtype=torch.uint8)
    for episode in np.unique(episodes):
        rows = np.flatnonzero(episodes == episode)
        start = meta.episodes[int(episode)][f"videos/{key}/from_timestamp"]
        path = reader.root / meta.get_video_file_path(int(episode), key)
        query = [start + float(t) for t in timestamps[rows]]
        out[torch.from_numpy(rows)] = decode_video_frames(
            path, query, reader._tolerance_s, reader._video_backend, return_uint8=True
        )
    return out


def _equal_with_nan(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.is_floating_point() and torch.allclose(a, b, rtol=0.0, atol=0.0, equal_nan=True)


def _equal_items(a: dict, b: dict) -> bool:
    """The same keys, dtypes and values, NaN equal to NaN (caril-dagger's score column is NaN where unscored)."""
    if a.keys() != b.keys():
        return False
    for key, value in b.items():
        if isinstance(value, torch.Tensor):
            same = a[key].dtype == value.dtype and a[key].shape == value.shape
            if not (same and (torch.equal(a[key], value) or _equal_with_nan(a[key], value))):
                return False
        elif a[key] != value:
            return False
    return True


def build_frame_cache(dataset, budget_bytes: int) -> tuple[FrameCache | None, str]:
    """A :class:`FrameCache` of ``dataset`` and what happened, or ``None`` and why not."""
    reason = unsupported_reason(dataset)
    if reason:
        return None, f"not cached: {reason}"
    import datasets

    reader = dataset.reader
    hf_dataset = reader.hf_dataset
    table = hf_dataset.data
    rows = len(hf_dataset)
    image_keys = [k for k, f in hf_dataset.features.items() if isinstance(f, datasets.Image)]
    video_keys = list(dataset.meta.video_keys)
    needed = sum(int(np.prod(dataset.meta.features[k]["shape"])) for k in (*image_keys, *video_keys)) * rows
    if needed > budget_bytes:
        return None, (
            f"not cached: its {rows} frames need {needed / 2**20:.0f} MB, over the budget of "
            f"{budget_bytes / 2**20:.0f} MB (${BUDGET_ENV})"
        )
    started = time.perf_counter()
    threads = os.cpu_count() or 1
    images = {k: _decode_images(table.column(k), hf_dataset.features[k], threads) for k in image_keys}
    videos = {k: _decode_videos(dataset, k, table) for k in video_keys}
    columns = {k: _column_tensor(table.column(k), f) for k, f in hf_dataset.features.items() if k not in image_keys}
    tasks = [str(name) for name in dataset.meta.tasks.index]
    cache = FrameCache(reader, columns, images, videos, tasks)
    from lerobot.datasets.dataset_reader import DatasetReader

    transforms = reader._image_transforms
    reader.clear_image_transforms()  # compare untransformed items (transforms may be random)
    try:
        for idx in sorted({0, rows // 2, rows - 1})[:_CHECK_ROWS]:
            if not _equal_items(cache.get_item(idx), DatasetReader.get_item(reader, idx)):
                return None, f"not cached: row {idx} decoded differently from LeRobot's reader"
    finally:
        reader.set_image_transforms(transforms)
    seconds = time.perf_counter() - started
    return cache, f"decoded {rows} frames ({cache.nbytes / 2**20:.0f} MB) into memory in {seconds:.1f} s"


def attach_frame_cache(dataset, budget_bytes: int | None = None) -> bool:
    """Serve ``dataset``'s items from a :class:`FrameCache` when it can (logged either way)."""
    budget = memory_budget_bytes() if budget_bytes is None else budget_bytes
    if budget <= 0:
        log.info("CARIL frame cache off ($%s=0): frames are decoded at every step", BUDGET_ENV)
        return False
    cache, message = build_frame_cache(dataset, budget)
    log.info("CARIL frame cache for %s: %s", dataset.repo_id, message)
    if cache is None:
        return False
    dataset.reader.get_item = cache.get_item  # this dataset's reader only
    return True
