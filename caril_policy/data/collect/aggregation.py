"""The last step of ``caril-collect``: the shards merged into the dataset, with its ``meta/caril.json``."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.datasets.aggregate import aggregate_datasets

from caril_policy.data.collect.dart import collection_world
from caril_policy.data.collect.shards import Staging
from caril_policy.data.lerobot_io import dataset_problem, read_columns, remove_dataset_dir
from caril_policy.data.metadata import (
    ACTION_KEY,
    CARIL_META_FORMAT,
    COLUMN_DOCS,
    EXECUTED_ACTION_KEY,
    EXPERT_STEERING_KEY,
    label_summary,
    write_caril_metadata,
)
from caril_policy.lerobot_patches import hf_datasets_cache, lerobot_speedups
from caril_policy.steering import SCALE_CANDIDATES, choose_steering_scale


def aggregate(plan: dict[str, Any], staging: Staging, output: Path, recording: dict[str, Any], log=print) -> dict:
    """Merge the finished shards (plan order) with LeRobot, add meta/caril.json, move it to ``output``."""
    done = staging.finished()
    missing = [e["plan_index"] for e in plan["episodes"] if e["plan_index"] not in done]
    if missing:
        raise RuntimeError(f"cannot aggregate: {len(missing)} episode(s) unrecorded, e.g. {missing[0]}")
    indices = [e["plan_index"] for e in plan["episodes"]]
    shutil.rmtree(staging.aggregate, ignore_errors=True)
    started = time.perf_counter()
    log(f"aggregating {len(indices)} episode shards with LeRobot's aggregate_datasets ...")
    with lerobot_speedups(), hf_datasets_cache(staging.hf_cache):
        aggregate_datasets(
            repo_ids=[f"{plan['repo_id']}-episode-{i:06d}" for i in indices],
            aggr_repo_id=plan["repo_id"],
            roots=[staging.shard_path(i) for i in indices],
            aggr_root=staging.aggregate,
            # One parquet file per shard: appending instead re-reads and rewrites the growing
            # destination file for every shard (quadratic in the number of episodes).
            concatenate_data=False,
        )
    aggregation_seconds = time.perf_counter() - started

    config = plan["config"]
    columns = read_columns(staging.aggregate, [ACTION_KEY, EXPERT_STEERING_KEY, EXECUTED_ACTION_KEY])
    action = columns[ACTION_KEY].astype(np.float32).reshape(-1)
    if config["steering_scale"] == "auto":
        scale = choose_steering_scale(torch.from_numpy(action), max_saturated=config["scale_max_saturated"])
        scale_choice = {
            "mode": "auto",
            "rule": "caril_policy.steering.choose_steering_scale: the largest candidate scale that clips "
            f"at most {config['scale_max_saturated']:.1%} of the recorded labels",
            "max_saturated": config["scale_max_saturated"],
        }
    else:
        scale = float(config["steering_scale"])
        scale_choice = {"mode": "given"}

    scale_choice["candidates"] = list(SCALE_CANDIDATES)
    summary = label_summary(action, scale, config["num_bins"])
    expert_deg = np.degrees(np.abs(columns[EXPERT_STEERING_KEY].astype(np.float64).reshape(-1)))
    range_deg = float(plan["steering_range_deg"])
    episodes_table = [
        {
            k: done[i].get(k)
            for k in (
                "plan_index",
                "town",
                "route",
                "repeat",
                "seed",
                "scenario_index",
                "frames",
                "goal_reached",
                "off_road",
                "truncated",
                "final_progress_fraction",
            )
        }
        | {"episode_index": n}
        for n, i in enumerate(indices)
    ]
    caril = {
        "format": CARIL_META_FORMAT,
        "kind": "raw",
        "steering_scale": float(scale),
        "steering_range_rad": float(plan["steering_range_rad"]),
        "steering_range_deg": float(range_deg),
        "num_bins": config["num_bins"],
        "frames": len(action),
        "episodes": len(indices),
        "towns": config["towns"],
        "routes": config["routes"],
        "scenarios": config.get("scenarios"),
        "world": collection_world(config, plan["steering_range_rad"]).to_dict(),
        "camera": config["camera"],
        "image_size": config["image_size"],
        "fps": config["fps"],
        "class_histogram": summary["class_histogram"],
        "bin_edges": summary["bin_edges"],
        "saturated_share": {
            **summary["saturated_share"],
            "labels_at_range": float((np.abs(action) >= 1.0).mean()),
            "expert_beyond_range": float((expert_deg > range_deg + 1e-6).mean()),
        },
        "label_quantiles": summary["label_quantiles"],
        "expert_steering_abs_deg_quantiles": {
            f"q{round(q * 100):02d}": float(np.quantile(expert_deg, q)) for q in (0.5, 0.9, 0.99)
        }
        | {"max": float(expert_deg.max())},
        "executed_minus_label_std": float(np.std(columns[EXECUTED_ACTION_KEY].astype(np.float64).reshape(-1) - action)),
        "steering_range_choice": plan["steering_range_choice"],
        "steering_scale_choice": scale_choice,
        "outcomes": {
            "goal_reached": sum(e["goal_reached"] for e in episodes_table),
            "off_road": sum(e["off_road"] for e in episodes_table),
            "truncated": sum(e["truncated"] for e in episodes_table),
        },
        "collection": {**plan["config"], "command": plan.get("command")},
        "columns": {k: v for k, v in COLUMN_DOCS.items() if k in plan["features"]},
        "episodes_table": episodes_table,
        "timing": {
            "recording_seconds_last_run": round(recording["seconds"], 2),
            "aggregation_seconds": round(aggregation_seconds, 2),
        },
    }
    write_caril_metadata(staging.aggregate, caril)
    problem = dataset_problem(staging.aggregate)
    if problem:
        raise RuntimeError(f"aggregated dataset is not complete: {problem}")
    if output.exists():
        remove_dataset_dir(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    os.rename(staging.aggregate, output)
    staging.remove()
    return caril | {"aggregation_seconds": aggregation_seconds}
