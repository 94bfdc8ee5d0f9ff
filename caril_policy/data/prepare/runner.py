"""What ``caril-prepare`` runs once its arguments are checked into a plan (:mod:`caril_policy.data.prepare.cli`):
balance, split and write the train and test splits with their ``meta/caril.json`` and ``summary.json``."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from caril_policy.data.lerobot_io import read_columns, remove_dataset_dir
from caril_policy.data.metadata import ACTION_KEY, write_caril_metadata
from caril_policy.data.prepare.frame_selection import balance, split_episodes
from caril_policy.data.prepare.prepare_summary import build_summary, split_caril
from caril_policy.data.prepare.split_writer import SPLITS, flips, write_split
from caril_policy.json_values import to_jsonable
from caril_policy.lerobot_patches import hf_datasets_cache, lerobot_speedups
from caril_policy.steering import bin_edges, steering_labels


def prepare(plan: dict[str, Any]) -> dict[str, Any]:
    """Balance, split, write both splits and ``summary.json`` in a staging directory, then move it to the output."""
    started = time.perf_counter()
    scale = float(plan["source_caril"]["steering_scale"])
    num_bins = plan["num_bins"]
    edges = bin_edges(num_bins)
    columns = read_columns(plan["input"], [ACTION_KEY, "episode_index", "frame_index", "index"])
    values = columns[ACTION_KEY]
    action = np.asarray(values.tolist(), dtype=np.float32).reshape(len(values), -1)[:, plan["steering_index"]]
    labels = steering_labels(torch.from_numpy(action), scale, edges).numpy()
    towns = np.array([plan["episode_towns"][int(e)] for e in columns["episode_index"]])

    in_used_towns = np.isin(towns, plan["train_towns"] + plan["split_towns"])
    candidate = in_used_towns.copy()
    saturated = np.abs(action) * scale > 1.0
    dropped_saturated = int((candidate & saturated).sum()) if plan["drop_saturated"] else 0
    if plan["drop_saturated"]:
        candidate &= ~saturated

    rng = np.random.default_rng(plan["seed"])
    keep_in_candidates, caps = balance(labels[candidate], towns[candidate], plan["max_per_bin"], num_bins, rng)
    keep = np.zeros(len(action), dtype=bool)
    keep[np.flatnonzero(candidate)[keep_in_candidates]] = True

    splits = split_episodes(plan["episode_towns"], plan["train_towns"], plan["split_towns"], plan["test_fraction"], rng)

    output: Path = plan["output"]
    staging = output.parent / f".{output.name}.preparing"
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    results = {}
    try:
        with lerobot_speedups(), hf_datasets_cache(staging / "hf_cache"):
            for split in SPLITS:
                flip = flips(plan["flip"], split)
                results[split] = write_split(plan, split, splits[split], keep, columns, staging / split, flip)
        summary = build_summary(plan, columns, labels, in_used_towns, keep, splits, results, caps, dropped_saturated)
        for split in SPLITS:
            write_caril_metadata(staging / split, split_caril(plan, split, summary, results[split]))
        (staging / "summary.json").write_text(json.dumps(to_jsonable(summary), indent=2) + "\n")
        if output.exists():
            remove_prepare_output(output)
        staging.rename(output)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    summary["seconds"] = round(time.perf_counter() - started, 2)
    return summary


def remove_prepare_output(path: Path) -> None:
    for split in SPLITS:
        remove_dataset_dir(path / split)
    (path / "summary.json").unlink(missing_ok=True)
    path.rmdir()
