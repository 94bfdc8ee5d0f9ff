"""Helpers for the data tests (no tests here): small raw-schema CARIL datasets written for real."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from lerobot.datasets import LeRobotDataset

from caril_policy.data.metadata import build_task, label_summary, raw_features, raw_frame, write_caril_metadata
from caril_policy.lerobot_patches import cache_task_index, lerobot_speedups

SCALE = 2.0
RANGE_RAD = 0.5
SIZE = (16, 24)  # not square: a swapped height/width shows


def frame_image(episode: int, frame: int, size=SIZE) -> np.ndarray:
    """A left-right asymmetric image that encodes (episode, frame)."""
    height, width = size
    image = np.zeros((height, width, 3), dtype=np.uint8)
    image[:, : width // 3, 0] = 200  # red band on the left: a flip moves it to the right
    image[0, :, 1] = np.arange(width, dtype=np.uint8) * 10  # a horizontal ramp in the first row
    image[1:, frame % width, 2] = 255
    image[-1, :, :] = episode * 20
    return image


def raw_labels(rng: np.random.Generator, frames: int) -> np.ndarray:
    """Centre-heavy labels: about half near 0, the rest spread over [-0.5, 0.5] (scale 2 -> [-1, 1])."""
    centre = rng.uniform(-0.04, 0.04, frames)
    spread = rng.uniform(-0.5, 0.5, frames)
    return np.where(rng.random(frames) < 0.5, centre, spread).astype(np.float32)


def write_raw_dataset(
    root: Path,
    towns: dict[str, int] | None = None,
    frames: int = 30,
    size=SIZE,
    route: str = "mixed",
    seed: int = 0,
    caril: bool = True,
) -> LeRobotDataset:
    """A dataset with the schema of caril-collect: ``towns`` maps town -> episode count."""
    towns = towns or {"town_a": 3, "town_b": 5}
    rng = np.random.default_rng(seed)
    dataset = LeRobotDataset.create(
        "local/raw", fps=10, features=raw_features(size, "front"), root=root, use_videos=False
    )
    episode = 0
    labels = []
    for town, count in towns.items():
        for _ in range(count):
            action = raw_labels(rng, frames)
            labels.append(action)
            for t in range(frames):
                dataset.add_frame(
                    raw_frame(
                        "front",
                        frame_image(episode, t, size),
                        build_task(town, route),
                        action=action[t : t + 1],
                        executed_action=np.clip(action[t : t + 1] + 0.1, -1, 1).astype(np.float32),
                        pose=[t, 2.0 * t, 0.1],
                        lane=[0.3 + 0.01 * t, -0.05],
                        progress=[0.8 * t, t / frames],
                        expert_steering=action[t : t + 1] * RANGE_RAD,
                    )
                )
            dataset.save_episode()
            episode += 1
    dataset.finalize()
    if caril:
        summary = label_summary(np.concatenate(labels), SCALE)
        write_caril_metadata(
            root,
            {
                "kind": "raw",
                "steering_scale": SCALE,
                "steering_range_rad": RANGE_RAD,
                "steering_range_deg": float(np.degrees(RANGE_RAD)),
                "towns": list(towns),
                "routes": [route],
                "camera": "front",
                "image_size": list(size),
                "frames": int(sum(towns.values()) * frames),
                "episodes": int(sum(towns.values())),
                "class_histogram": summary["class_histogram"],
                "saturated_share": summary["saturated_share"],
                "label_quantiles": summary["label_quantiles"],
                "collection": {"command": "written by tests/test_data_support.py"},
            },
        )
    return LeRobotDataset("local/raw", root=root)


def read_table(root: Path, columns: list[str] | None = None):
    """All rows of a dataset's parquet files (pyarrow), sorted by ``index``."""
    files = sorted((Path(root) / "data").glob("*/*.parquet"))
    table = pq.read_table(files, columns=columns)
    return table.sort_by("index") if "index" in table.column_names else table


def decode_png(data: bytes) -> np.ndarray:
    import io

    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def record_small_dataset(root: Path, speedups: bool) -> None:
    """Three episodes of two tasks in the raw schema, written by LeRobot with or without the speed-ups."""
    features = raw_features((16, 24), "front")

    def write():
        ds = LeRobotDataset.create("local/x", fps=10, features=features, root=root, use_videos=False)
        if speedups:
            cache_task_index(ds.meta)
        for episode, town in enumerate(("town_a", "town_b", "town_a")):
            for t in range(7):
                frame = {
                    key: np.full(ft["shape"], 0.1 * t + episode, dtype=np.float32)
                    for key, ft in features.items()
                    if ft["dtype"] == "float32"
                }
                frame["observation.images.front"] = frame_image(episode, t)
                frame["task"] = build_task(town, "mixed")
                ds.add_frame(frame)
            ds.save_episode()
        ds.finalize()

    if speedups:
        with lerobot_speedups():
            write()
    else:
        write()
