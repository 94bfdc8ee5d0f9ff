"""One prepared split written as a LeRobotDataset: the kept frames, their mirrored copies and provenance."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from caril_policy.data.metadata import (
    ACTION_KEY,
    SOURCE_EPISODE_KEY,
    SOURCE_FLIPPED_KEY,
    SOURCE_FRAME_KEY,
    provenance_features,
    uses_video,
)

SPLITS = ("train", "test")


def flips(flip: str, split: str) -> bool:
    """Whether ``--flip`` (train, all or none) gives ``split`` mirrored copies."""
    return flip == "all" or (flip == "train" and split == "train")


def _mirror_value(key: str, value: np.ndarray, mirrored_components: dict[str, tuple[int, ...]]) -> np.ndarray:
    components = mirrored_components.get(key)
    if components is None:
        return value
    value = value.copy()
    value[list(components)] = -value[list(components)]
    return value


def mirror_frame(frame: dict[str, Any], cameras: set[str], mirrored_components: dict[str, tuple[int, ...]]) -> dict:
    """The horizontally mirrored copy of ``frame`` (as ``add_frame`` takes it): every camera image reversed
    left-right and the signed components of ``mirrored_components`` negated (the steering label, so its class
    mirrors too: :func:`caril_policy.steering.mirror_bin`). caril-prepare and caril-dagger both mirror with it."""
    return {
        key: np.ascontiguousarray(value[:, ::-1]) if key in cameras else _mirror_value(key, value, mirrored_components)
        for key, value in frame.items()
    }


def _feature_value(spec: dict, value: Any) -> np.ndarray:
    array = np.asarray(value, dtype=np.dtype(spec["dtype"]))
    return array.reshape(tuple(spec["shape"]))


def write_split(
    plan: dict[str, Any],
    split: str,
    episodes: list[int],
    keep: np.ndarray,
    columns: dict[str, np.ndarray],
    root: Path,
    flip: bool,
) -> dict[str, Any]:
    """Write one split as a LeRobotDataset at ``root``; returns what it wrote."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.constants import DEFAULT_FEATURES
    from tqdm import tqdm

    source_meta = plan["meta"]
    value_features = {
        key: {**ft, "shape": tuple(ft["shape"])}
        for key, ft in source_meta.features.items()
        if key not in DEFAULT_FEATURES
    }
    features = {**value_features, **provenance_features()}
    repo_id = f"{plan['base_repo_id']}_{split}"
    dataset = LeRobotDataset.create(
        repo_id,
        fps=source_meta.fps,
        features=features,
        root=root,
        robot_type=source_meta.robot_type,
        use_videos=uses_video(features),  # the source's storage
        image_writer_threads=plan["image_writer_threads"],
    )
    source = LeRobotDataset(plan["repo_id"], root=plan["input"], return_uint8=True)
    rows = source.hf_dataset.with_format(None)
    row_of_index = {int(v): i for i, v in enumerate(rows.data.column("index").to_numpy())}
    cameras = set(plan["camera_keys"])
    videos = {key for key in cameras if value_features[key]["dtype"] == "video"}  # decoded by LeRobot
    value_keys = [key for key in value_features if key not in cameras]

    written_episodes: list[dict[str, Any]] = []
    actions: list[np.ndarray] = []
    frames_total = 0
    progress = tqdm(episodes, desc=f"writing {split}", unit="episode", dynamic_ncols=True)
    for source_episode in progress:
        selected = np.flatnonzero((columns["episode_index"] == source_episode) & keep)
        if len(selected) == 0:
            written_episodes.append({"source_episode": source_episode, "frames": 0, "flipped": False})
            continue
        source_rows = [row_of_index[int(columns["index"][i])] for i in selected]
        batch = rows[source_rows]
        task = plan["episode_tasks"][source_episode]
        originals = []
        for j in range(len(selected)):
            frame: dict[str, Any] = {"task": task}
            for key in cameras:
                if key in videos:
                    frame[key] = source[source_rows[j]][key].permute(1, 2, 0).numpy()
                else:
                    frame[key] = np.asarray(batch[key][j].convert("RGB"))
            for key in value_keys:
                frame[key] = _feature_value(features[key], batch[key][j])
            originals.append(frame)
        for mirrored in (False, True) if flip else (False,):
            for original, i in zip(originals, selected, strict=True):
                frame = mirror_frame(original, cameras, plan["mirrored_components"]) if mirrored else dict(original)
                frame[SOURCE_EPISODE_KEY] = np.array([source_episode], dtype=np.int64)
                frame[SOURCE_FRAME_KEY] = np.array([int(columns["frame_index"][i])], dtype=np.int64)
                frame[SOURCE_FLIPPED_KEY] = np.array([mirrored], dtype=bool)
                actions.append(frame[ACTION_KEY][[plan["steering_index"]]])
                dataset.add_frame(frame)
            dataset.save_episode()
            frames_total += len(selected)
            written_episodes.append({"source_episode": source_episode, "frames": len(selected), "flipped": mirrored})
        progress.set_postfix(frames=frames_total)
    progress.close()
    dataset.finalize()
    action = np.concatenate(actions) if actions else np.zeros(0, dtype=np.float32)
    return {
        "repo_id": repo_id,
        "frames": frames_total,
        "episodes": sum(1 for e in written_episodes if e["frames"] > 0),
        "episode_map": written_episodes,
        "action": action,
    }
