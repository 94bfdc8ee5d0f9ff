"""The training dataset of a caril-dagger run, round by round, in LeRobot's format.

Round 0 is the prepared training split with the provenance columns of
:func:`~caril_policy.data.metadata.dagger_features` added by LeRobot's ``add_features`` (round 0, no
score, expert driving). Each round writes its labelled frames as a LeRobotDataset of the same features
(per scenario one episode, the frames in the order visited, and its mirrored copy, as caril-prepare
mirrors the demonstrations) and LeRobot's ``aggregate_datasets``
appends it to the previous round's dataset; stats come from LeRobot, ``meta/caril.json`` from the
source plus a ``dagger`` record of every round. Every dataset is written next to its final path and
renamed into place, so an interrupted round never leaves one that looks complete.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.aggregate import aggregate_datasets
from lerobot.datasets.compute_stats import get_feature_stats
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.dataset_tools import add_features
from lerobot.datasets.io_utils import load_stats, write_stats

from caril_policy.caril_metadata import read_caril_metadata, write_caril_metadata, write_text_atomic
from caril_policy.data.lerobot_io import remove_dataset_dir
from caril_policy.data.metadata import (
    COLUMN_DOCS,
    DAGGER_EXPERT_KEY,
    DAGGER_ROUND_KEY,
    DAGGER_SCORE_KEY,
    MIRRORED_COMPONENTS,
    SOURCE_EPISODE_KEY,
    SOURCE_FLIPPED_KEY,
    SOURCE_FRAME_KEY,
    build_task,
    dagger_features,
    image_key,
    raw_frame,
)
from caril_policy.data.prepare.split_writer import mirror_frame
from caril_policy.json_values import to_jsonable
from caril_policy.lerobot_patches import lerobot_speedups, quiet_datasets

LEROBOT_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
ROUND_RECORD = "meta/dagger_round.json"


def _staging(path: Path) -> Path:
    staging = path.with_name(path.name + ".writing")
    if staging.exists():
        shutil.rmtree(staging)
    return staging


def _publish(staging: Path, path: Path) -> None:
    if path.exists():
        remove_dataset_dir(path)
    os.rename(staging, path)


def write_base(source: Path, output: Path, repo_id: str) -> None:
    """Round 0: the dataset at ``source`` with the provenance columns added (LeRobot's ``add_features``)."""

    staging = _staging(output)
    with lerobot_speedups(), quiet_datasets():
        dataset = LeRobotDataset(repo_id=f"local/{source.name}", root=source)
        frames = dataset.meta.total_frames
        values = {
            DAGGER_ROUND_KEY: np.zeros((frames, 1), dtype=np.int64),
            DAGGER_SCORE_KEY: np.full((frames, 1), np.nan, dtype=np.float32),
            DAGGER_EXPERT_KEY: np.ones((frames, 1), dtype=bool),
        }
        add_features(dataset, {key: (values[key], info) for key, info in dagger_features().items()}, staging, repo_id)
    # add_features leaves the new columns without stats; LeRobot's own function gives them.
    stats = load_stats(staging) | {
        key: get_feature_stats(value.astype(np.float64), axis=0, keepdims=False) for key, value in values.items()
    }
    write_stats(stats, staging)
    meta = read_caril_metadata(source)
    meta["columns"] = meta.get("columns", {}) | {key: COLUMN_DOCS[key] for key in dagger_features()}
    meta["dagger"] = {"source": str(source.resolve()), "rounds": []}
    write_caril_metadata(staging, meta)
    _publish(staging, output)


def write_labels(
    root: Path, repo_id: str, base: Path, visits: list[dict], chosen: list[int], scenarios, record: dict
) -> None:
    """The labelled frames ``visits[chosen]`` (at least one) as a LeRobotDataset with ``base``'s features
    at ``root``, labelled with the expert's action at each state: per scenario one episode in the order
    visited and one of its mirrored copies (caril-prepare's :func:`mirror_frame`: image reversed, steering
    and lane negated, ``source.flipped`` true); ``record`` (the round's summary) goes to its
    ``meta/dagger_round.json``. A round that labels nothing (hg_dagger without a take-over) writes the
    record alone."""
    staging = _staging(root)
    if not chosen:
        (staging / ROUND_RECORD).parent.mkdir(parents=True)
        write_text_atomic(staging / ROUND_RECORD, json.dumps(to_jsonable(record), indent=2))
        os.rename(staging, root)
        return
    meta = LeRobotDatasetMetadata(repo_id=f"local/{base.name}", root=base)
    features = {key: value for key, value in meta.features.items() if key not in LEROBOT_COLUMNS}
    camera = next(key for key in features if key.startswith("observation.images.")).removeprefix("observation.images.")
    episodes: dict[int, list[dict]] = {}
    for index in chosen:
        visit = visits[index]
        scenario = scenarios[visit["scenario"]]
        frame = raw_frame(
            camera,
            visit["image"],
            build_task(scenario.suite, scenario.route.name),
            action=visit["action"],
            executed_action=visit["executed_action"],
            pose=visit["pose"],
            lane=visit["lane"],
            progress=visit["progress"],
            expert_steering=visit["expert_steering"],
        )
        episodes.setdefault(visit["scenario"], []).append(
            frame
            | {
                SOURCE_EPISODE_KEY: np.array([-1]),
                SOURCE_FRAME_KEY: np.array([-1]),
                DAGGER_ROUND_KEY: np.array([record["round"]]),
                DAGGER_SCORE_KEY: np.array([visit["score"]], dtype=np.float32),
                DAGGER_EXPERT_KEY: np.array([visit["expert_driving"]]),
            }
        )
    with lerobot_speedups(), quiet_datasets():
        dataset = LeRobotDataset.create(repo_id, fps=meta.fps, features=features, root=staging, use_videos=False)
        for frames in episodes.values():
            for mirrored in (False, True):
                for frame in frames:
                    copy = mirror_frame(frame, {image_key(camera)}, MIRRORED_COMPONENTS) if mirrored else frame
                    dataset.add_frame(copy | {SOURCE_FLIPPED_KEY: np.array([mirrored])})
                dataset.save_episode()
        dataset.finalize()
    write_text_atomic(staging / ROUND_RECORD, json.dumps(to_jsonable(record), indent=2))
    _publish(staging, root)


def read_round_record(labels: Path) -> dict:
    """The summary a round wrote with its labels."""
    return json.loads((labels / ROUND_RECORD).read_text())


def append(previous: Path, labels: Path, output: Path, repo_id: str, record: dict) -> None:
    """``previous`` + the episodes of ``labels``, ``record["label_copies"]`` times, at ``output`` (LeRobot's
    ``aggregate_datasets``), with ``record`` (this round's settings and counts) added to the ``dagger`` record
    of ``meta/caril.json``."""

    staging = _staging(output)
    meta = read_caril_metadata(previous)
    sources = [previous] + [labels] * record["label_copies"]
    if record["labels"] == 0:  # nothing labelled: the previous dataset again, with this round's record
        shutil.copytree(previous, staging)
        meta["dagger"]["rounds"].append(record)
        write_caril_metadata(staging, meta)
        _publish(staging, output)
        return
    with lerobot_speedups(), quiet_datasets():
        aggregate_datasets(
            repo_ids=[f"local/{path.name}" for path in sources],
            aggr_repo_id=repo_id,
            roots=sources,
            aggr_root=staging,
            concatenate_data=False,
        )
        merged = LeRobotDatasetMetadata(repo_id=repo_id, root=staging)
        meta["frames"], meta["episodes"] = merged.total_frames, merged.total_episodes
    meta["dagger"]["rounds"].append(record)
    write_caril_metadata(staging, meta)
    _publish(staging, output)
