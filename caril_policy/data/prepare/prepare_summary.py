"""What ``caril-prepare`` reports: ``summary.json``, each split's ``meta/caril.json`` and the printed table."""

from __future__ import annotations

import math

import numpy as np

from caril_policy.data.metadata import (
    CARIL_META_FORMAT,
    COLUMN_DOCS,
    class_histogram,
    label_summary,
)
from caril_policy.data.prepare.split_writer import SPLITS, flips


def build_summary(plan, columns, labels, in_used_towns, keep, splits, results, caps, dropped_saturated) -> dict:
    """``summary.json``: the settings, the caps used, and per split its episodes and class histograms."""
    num_bins = plan["num_bins"]
    scale = float(plan["source_caril"]["steering_scale"])
    per_split = {}
    for split in SPLITS:
        in_split = np.isin(columns["episode_index"], splits[split])
        before = in_split & in_used_towns
        per_split[split] = {
            "repo_id": results[split]["repo_id"],
            "source_episodes": splits[split],
            "towns": sorted({plan["episode_towns"][e] for e in splits[split]}),
            "routes": sorted({plan["episode_routes"][e] for e in splits[split]}),
            "frames_before": int(before.sum()),
            "frames_balanced": int((in_split & keep).sum()),
            "frames": results[split]["frames"],
            "episodes": results[split]["episodes"],
            "histogram_before": np.bincount(labels[before], minlength=num_bins).tolist(),
            "histogram_balanced": np.bincount(labels[in_split & keep], minlength=num_bins).tolist(),
            "histogram_after": class_histogram(results[split]["action"], scale, num_bins),
            "flipped": flips(plan["flip"], split),
            "empty_source_episodes": [e["source_episode"] for e in results[split]["episode_map"] if e["frames"] == 0],
        }
    return {
        "format": CARIL_META_FORMAT,
        "input": str(plan["input"]),
        "input_repo_id": plan["repo_id"],
        "output": str(plan["output"]),
        "steering_scale": scale,
        "num_bins": num_bins,
        "source_frames": len(labels),
        "source_episodes": len(plan["episode_towns"]),
        "train_towns": plan["train_towns"],
        "split_towns": plan["split_towns"],
        "excluded_towns": plan["excluded_towns"],
        "test_fraction": plan["test_fraction"],
        "max_per_bin": plan["max_per_bin"],
        "max_per_bin_rule": (
            "given by --max-per-bin"
            if plan["max_per_bin"] is not None
            else "default: ceil(frames of the town / num_bins), per town"
        ),
        "caps_per_town": caps,
        "drop_saturated": plan["drop_saturated"],
        "dropped_saturated_frames": dropped_saturated,
        "flip": plan["flip"],
        "mirrored_columns": {k: list(v) for k, v in plan["mirrored_components"].items()},
        "seed": plan["seed"],
        "splits": per_split,
    }


def split_caril(plan: dict, split: str, summary: dict, result: dict) -> dict:
    """The ``meta/caril.json`` of one split: the source's steering scale and range, its labels, its record."""
    source = plan["source_caril"]
    scale = float(source["steering_scale"])
    record = dict(summary)
    record.pop("splits")
    stats = label_summary(result["action"], scale, plan["num_bins"])
    info = summary["splits"][split]
    return {
        "format": CARIL_META_FORMAT,
        "kind": "prepared",
        "split": split,
        "steering_scale": scale,
        "steering_range_rad": None if source["steering_range_rad"] is None else float(source["steering_range_rad"]),
        "steering_range_deg": (
            None
            if source["steering_range_rad"] is None
            else float(source.get("steering_range_deg", math.degrees(source["steering_range_rad"])))
        ),
        "steering_action": source.get("steering_action"),
        "num_bins": plan["num_bins"],
        "frames": result["frames"],
        "episodes": result["episodes"],
        "towns": info["towns"],
        "routes": info["routes"],
        "class_histogram": stats["class_histogram"],
        "class_histogram_before": info["histogram_before"],
        "bin_edges": stats["bin_edges"],
        "saturated_share": stats["saturated_share"],
        "label_quantiles": stats["label_quantiles"],
        "camera": source.get("camera"),
        "image_size": source.get("image_size"),
        "world": source.get("world"),
        "fps": plan["meta"].fps,
        "columns": {k: v for k, v in COLUMN_DOCS.items() if k in plan["meta"].features or k.startswith("source.")},
        "source": {
            "root": str(plan["input"]),
            "repo_id": plan["repo_id"],
            "frames": summary["source_frames"],
            "episodes": summary["source_episodes"],
            "collection": source.get("collection"),
        },
        "preprocessing": {**record, "split": split, **{k: v for k, v in info.items() if k != "repo_id"}},
        "episode_map": result["episode_map"],
    }


def print_summary(summary: dict) -> None:
    """The sources, the caps and each split's class histograms before / after balancing and flipping."""
    num_bins = summary["num_bins"]
    print(
        f"source: {summary['source_frames']} frames, {summary['source_episodes']} episodes; "
        f"scale {summary['steering_scale']}; train towns {summary['train_towns']}, "
        f"split towns {summary['split_towns']} (test fraction {summary['test_fraction']})"
        + (f"; excluded {summary['excluded_towns']}" if summary["excluded_towns"] else "")
    )
    print(f"cap per class: {summary['caps_per_town']} ({summary['max_per_bin_rule']})")
    header = "class".ljust(22) + "".join(f"{c:>7d}" for c in range(num_bins)) + "    total"
    for split, info in summary["splits"].items():
        print(f"\n{split}: {info['episodes']} episodes, {info['frames']} frames -> {info['repo_id']}")
        print(header)
        for name, key in (
            ("before", "histogram_before"),
            ("balanced", "histogram_balanced"),
            ("after", "histogram_after"),
        ):
            counts = info[key]
            print(f"  {name:<20}" + "".join(f"{c:>7d}" for c in counts) + f"{sum(counts):>9d}")
