"""``caril-prepare``: the paper's preprocessing of a raw CARIL dataset into train and test datasets.

Steps (paper, "Experimental Setup / Data preprocessing", with the reference code's bugs fixed):

a) **balance**: the frames of each town are binned into the ``N`` (11) steering classes of
   ``caril_policy.steering`` (scale from the raw dataset's ``meta/caril.json``) and every class is
   capped at ``--max-per-bin`` frames, a seeded random choice deciding which frames stay. Default cap
   (no ``--max-per-bin``): ``ceil(frames of the town / N)``, the count each class would hold if the
   labels were uniform, so only over-represented classes (straight driving) are cut. Like the paper,
   each town is balanced on its own. ``--drop-saturated`` first removes the frames whose scaled label
   is clipped (the paper keeps ``|steer| <= 0.25`` for its x4 scale).
b) **split by episode**: every episode of a ``--train-towns`` town goes to train (paper: Town06); the
   episodes of each ``--split-towns`` town are shuffled (seeded) and ``--test-fraction`` of them
   (paper: 0.4, Town04) go to test, at least one and at most all but one. Balancing is done before
   the split and works on frames, the split on whole episodes, so no source episode has frames in
   both splits.
c) **flip**: each kept frame of a flipped split gets a mirrored copy (``--flip train``, the default,
   flips only the training split; ``all`` also the test split; ``none`` disables it): image columns
   reversed, and the signed columns negated: ``action``, ``executed_action``, both components of
   ``ground_truth.lane`` (lateral offset, heading error) and ``ground_truth.expert_steering``. The
   class then mirrors through ``steering_labels`` (``N - 1 - c`` away from inner edges). Pose and
   progress describe the source world and are kept. A mirrored copy is its own episode, written
   right after its source episode, in the same split.
d) **provenance**: ``source.episode_index``, ``source.frame_index`` and ``source.flipped`` columns.

Balanced episodes are frame SUBSETS of the source episodes: their ``timestamp`` / ``frame_index``
count the kept frames, not time. That is fine for a single-frame policy like CARIL, not for a
temporal one (use ``source.frame_index`` or skip balancing there).

Output: ``<output>/train`` and ``<output>/test`` (two LeRobotDatasets, stats recomputed by LeRobot
from the frames written, so ``lerobot-train`` can never see test episodes) each with a
``meta/caril.json`` carrying the source's ``steering_scale`` / ``steering_range_rad`` and the
preprocessing record, and ``<output>/summary.json`` (also printed).
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from caril_policy.data.cli import HelpFormatter
from caril_policy.data.lerobot_io import (
    dataset_problem,
    hf_datasets_cache,
    lerobot_speedups,
    read_columns,
    remove_dataset_dir,
)
from caril_policy.data.metadata import (
    ACTION_KEY,
    CARIL_META_FORMAT,
    COLUMN_DOCS,
    DEFAULT_NUM_BINS,
    MIRRORED_COMPONENTS,
    SOURCE_EPISODE_KEY,
    SOURCE_FLIPPED_KEY,
    SOURCE_FRAME_KEY,
    camera_keys,
    class_histogram,
    label_summary,
    parse_task,
    provenance_features,
    read_caril_metadata,
    to_jsonable,
    write_caril_metadata,
)
from caril_policy.steering import bin_edges, steering_labels

DEFAULT_TRAIN_TOWNS = ("town_a",)
DEFAULT_SPLIT_TOWNS = ("town_b",)
SPLITS = ("train", "test")


class UsageError(ValueError):
    """Bad input, reported before any work starts."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="caril-prepare",
        description=(
            "Apply the CARIL paper's preprocessing to a raw dataset recorded by caril-collect: cap the "
            "frames per steering class, split by episode (train towns -> train; split towns -> "
            "train/test), add mirrored copies, and write <output>/train and <output>/test as two "
            "LeRobotDatasets with fresh stats and meta/caril.json."
        ),
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--input", required=True, type=Path, help="root of the raw LeRobotDataset")
    parser.add_argument(
        "--repo-id",
        default=None,
        help="repo id of the raw dataset (only names it; default local/<input dir name>)",
    )
    parser.add_argument("--output", required=True, type=Path, help="output directory (gets train/ and test/)")
    parser.add_argument(
        "--output-repo-id",
        default=None,
        help="base repo id of the outputs; the splits become <base>_train and <base>_test "
        "(default: <repo-id>_prepared)",
    )
    parser.add_argument(
        "--train-towns",
        default=",".join(DEFAULT_TRAIN_TOWNS),
        help="comma-separated towns whose episodes all go to train (paper: Town06); '' for none",
    )
    parser.add_argument(
        "--split-towns",
        default=",".join(DEFAULT_SPLIT_TOWNS),
        help="comma-separated towns whose episodes are split train/test (paper: Town04); '' for none",
    )
    parser.add_argument(
        "--test-fraction", type=float, default=0.4, help="share of each split town's episodes put in test"
    )
    parser.add_argument(
        "--max-per-bin",
        type=int,
        default=None,
        help="cap on the frames per steering class and town (default: ceil(frames of the town / num_bins))",
    )
    parser.add_argument("--num-bins", type=int, default=DEFAULT_NUM_BINS, help="number of steering classes")
    parser.add_argument(
        "--flip",
        choices=("train", "all", "none"),
        default="train",
        help="which splits get mirrored copies of their frames",
    )
    parser.add_argument(
        "--drop-saturated",
        action="store_true",
        help="drop frames whose scaled label is clipped (|action| * scale > 1) before balancing",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the balancing choice and the split")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output directory")
    parser.add_argument("--image-writer-threads", type=int, default=2, help="threads LeRobot uses to encode PNG frames")
    return parser


def _town_list(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def validate(args: argparse.Namespace) -> dict[str, Any]:
    """Check everything that can be checked before work starts; return the resolved plan."""
    problem = dataset_problem(args.input)
    if problem:
        raise UsageError(f"--input: {problem}")
    try:
        source_caril = read_caril_metadata(args.input)
    except (FileNotFoundError, ValueError) as error:
        raise UsageError(f"--input: {error}") from None
    if source_caril.get("kind") == "prepared":
        raise UsageError(f"--input {args.input} is already a prepared split; pass the raw dataset")

    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    repo_id = args.repo_id or f"local/{args.input.resolve().name}"
    meta = LeRobotDatasetMetadata(repo_id, root=args.input)
    features = meta.features
    cameras = camera_keys(features)
    if not cameras:
        raise UsageError(f"--input {args.input} has no image feature")
    if ACTION_KEY not in features or tuple(features[ACTION_KEY]["shape"]) != (1,):
        raise UsageError(f"--input {args.input} needs a steering 'action' feature of shape (1,)")
    if any(key in features for key in provenance_features()):
        raise UsageError(f"--input {args.input} already has provenance columns: it is a prepared dataset")

    episode_towns: dict[int, str] = {}
    episode_tasks: dict[int, str] = {}
    episode_routes: dict[int, str] = {}
    for index, tasks in zip(meta.episodes["episode_index"], meta.episodes["tasks"], strict=True):
        if len(tasks) != 1:
            raise UsageError(f"--input: episode {index} has {len(tasks)} tasks; a CARIL episode has one")
        try:
            town, route = parse_task(tasks[0])
        except ValueError as error:
            raise UsageError(f"--input: episode {index}: {error}") from None
        episode_towns[int(index)] = town
        episode_routes[int(index)] = route
        episode_tasks[int(index)] = tasks[0]
    towns_present = sorted(set(episode_towns.values()))

    train_towns = _town_list(args.train_towns)
    split_towns = _town_list(args.split_towns)
    unknown = sorted(set(train_towns + split_towns) - set(towns_present))
    if unknown:
        raise UsageError(f"unknown town(s) {', '.join(unknown)}: the dataset holds {', '.join(towns_present)}")
    both = sorted(set(train_towns) & set(split_towns))
    if both:
        raise UsageError(f"town(s) {', '.join(both)} named in both --train-towns and --split-towns")
    if not split_towns:
        raise UsageError("--split-towns is empty: the test split would be empty")
    if not 0.0 < args.test_fraction < 1.0:
        raise UsageError(f"--test-fraction must be in (0, 1), got {args.test_fraction}")
    for town in split_towns:
        count = sum(1 for t in episode_towns.values() if t == town)
        if count < 2:
            raise UsageError(
                f"split town {town} has {count} episode(s); at least 2 are needed to put one in each split"
            )
    if args.max_per_bin is not None and args.max_per_bin <= 0:
        raise UsageError(f"--max-per-bin must be positive, got {args.max_per_bin}")
    if args.num_bins < 2:
        raise UsageError(f"--num-bins must be at least 2, got {args.num_bins}")
    if args.image_writer_threads < 0:
        raise UsageError("--image-writer-threads must be >= 0")

    output = args.output
    if output.exists() and not output.is_dir():
        raise UsageError(f"--output {output} is a file")
    if output.exists() and any(output.iterdir()):
        if not args.overwrite:
            raise UsageError(f"--output {output} exists; pass --overwrite to replace it")
        if not _is_prepare_output(output):
            raise UsageError(f"--output {output} exists and is not a caril-prepare output; refusing to replace it")
    if output.resolve() == args.input.resolve() or args.input.resolve() in output.resolve().parents:
        raise UsageError("--output must not be the input dataset or inside it")

    base_repo_id = args.output_repo_id or f"{repo_id}_prepared"
    return {
        "input": args.input,
        "repo_id": repo_id,
        "output": output,
        "base_repo_id": base_repo_id,
        "meta": meta,
        "camera_keys": cameras,
        "source_caril": source_caril,
        "episode_towns": episode_towns,
        "episode_routes": episode_routes,
        "episode_tasks": episode_tasks,
        "towns_present": towns_present,
        "train_towns": train_towns,
        "split_towns": split_towns,
        "excluded_towns": sorted(set(towns_present) - set(train_towns) - set(split_towns)),
        "test_fraction": args.test_fraction,
        "max_per_bin": args.max_per_bin,
        "num_bins": args.num_bins,
        "flip": args.flip,
        "drop_saturated": args.drop_saturated,
        "seed": args.seed,
        "image_writer_threads": args.image_writer_threads,
    }


def _is_prepare_output(path: Path) -> bool:
    return (path / "summary.json").is_file() or all((path / split / "meta" / "info.json").is_file() for split in SPLITS)


# ----------------------------------------------------------------------------------------------
# selection


def balance(
    labels: np.ndarray, groups: np.ndarray, cap: int | None, num_bins: int, rng: np.random.Generator
) -> tuple[np.ndarray, dict[str, int]]:
    """Boolean mask keeping at most ``cap`` frames per (group, class); a seeded random choice.

    ``cap=None`` applies the default rule per group: ``ceil(frames in the group / num_bins)``.
    Returns the mask and the cap used for each group.
    """
    keep = np.zeros(len(labels), dtype=bool)
    caps = {}
    for group in sorted(set(groups.tolist())):
        in_group = groups == group
        group_cap = cap if cap is not None else math.ceil(int(in_group.sum()) / num_bins)
        caps[str(group)] = int(group_cap)
        for cls in range(num_bins):
            members = np.flatnonzero(in_group & (labels == cls))
            if len(members) > group_cap:
                members = np.sort(rng.choice(members, size=group_cap, replace=False))
            keep[members] = True
    return keep, caps


def split_episodes(
    episode_towns: dict[int, str],
    train_towns: list[str],
    split_towns: list[str],
    test_fraction: float,
    rng: np.random.Generator,
) -> dict[str, list[int]]:
    """Episode indices of each split; whole episodes only."""
    splits: dict[str, list[int]] = {"train": [], "test": []}
    for town in train_towns:
        splits["train"] += [e for e, t in episode_towns.items() if t == town]
    for town in split_towns:
        episodes = sorted(e for e, t in episode_towns.items() if t == town)
        n_test = min(max(1, round(test_fraction * len(episodes))), len(episodes) - 1)
        order = rng.permutation(len(episodes))
        test = {episodes[i] for i in order[:n_test]}
        splits["test"] += sorted(test)
        splits["train"] += [e for e in episodes if e not in test]
    return {name: sorted(eps) for name, eps in splits.items()}


# ----------------------------------------------------------------------------------------------
# writing


def _mirror_value(key: str, value: np.ndarray) -> np.ndarray:
    components = MIRRORED_COMPONENTS.get(key)
    if components is None:
        return value
    value = value.copy()
    value[list(components)] = -value[list(components)]
    return value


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
        use_videos=False,
        image_writer_threads=plan["image_writer_threads"],
    )
    source = LeRobotDataset(plan["repo_id"], root=plan["input"])
    rows = source.hf_dataset.with_format(None)
    row_of_index = {int(v): i for i, v in enumerate(rows.data.column("index").to_numpy())}
    cameras = set(plan["camera_keys"])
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
        batch = rows[[row_of_index[int(columns["index"][i])] for i in selected]]
        task = plan["episode_tasks"][source_episode]
        for mirrored in (False, True) if flip else (False,):
            for j, i in enumerate(selected):
                frame: dict[str, Any] = {"task": task}
                for key in cameras:
                    image = np.asarray(batch[key][j].convert("RGB"))
                    frame[key] = np.ascontiguousarray(image[:, ::-1]) if mirrored else image
                for key in value_keys:
                    value = _feature_value(features[key], batch[key][j])
                    frame[key] = _mirror_value(key, value) if mirrored else value
                frame[SOURCE_EPISODE_KEY] = np.array([source_episode], dtype=np.int64)
                frame[SOURCE_FRAME_KEY] = np.array([int(columns["frame_index"][i])], dtype=np.int64)
                frame[SOURCE_FLIPPED_KEY] = np.array([mirrored], dtype=bool)
                actions.append(frame[ACTION_KEY])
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


def run(plan: dict[str, Any]) -> dict[str, Any]:
    started = time.perf_counter()
    scale = float(plan["source_caril"]["steering_scale"])
    num_bins = plan["num_bins"]
    edges = bin_edges(num_bins)
    columns = read_columns(plan["input"], [ACTION_KEY, "episode_index", "frame_index", "index"])
    action = columns[ACTION_KEY].astype(np.float32).reshape(-1)
    labels = steering_labels(torch.from_numpy(action), scale, edges).numpy()
    towns = np.array([plan["episode_towns"][int(e)] for e in columns["episode_index"]])

    used_towns = plan["train_towns"] + plan["split_towns"]
    candidate = np.isin(towns, used_towns)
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
                flip = plan["flip"] == "all" or (plan["flip"] == "train" and split == "train")
                results[split] = write_split(plan, split, splits[split], keep, columns, staging / split, flip)
        summary = _summary(plan, columns, labels, keep, candidate, splits, results, caps, dropped_saturated)
        for split in SPLITS:
            write_caril_metadata(staging / split, _split_caril(plan, split, summary, results[split]))
        import json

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


def _summary(plan, columns, labels, keep, candidate, splits, results, caps, dropped_saturated) -> dict:
    num_bins = plan["num_bins"]
    scale = float(plan["source_caril"]["steering_scale"])
    action = columns[ACTION_KEY].astype(np.float32).reshape(-1)
    per_split = {}
    for split in SPLITS:
        in_split = np.isin(columns["episode_index"], splits[split])
        before = in_split & np.isin(
            np.array([plan["episode_towns"][int(e)] for e in columns["episode_index"]]),
            plan["train_towns"] + plan["split_towns"],
        )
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
            "flipped": plan["flip"] == "all" or (plan["flip"] == "train" and split == "train"),
            "empty_source_episodes": [e["source_episode"] for e in results[split]["episode_map"] if e["frames"] == 0],
        }
    return {
        "format": CARIL_META_FORMAT,
        "input": str(plan["input"]),
        "input_repo_id": plan["repo_id"],
        "output": str(plan["output"]),
        "steering_scale": scale,
        "num_bins": num_bins,
        "source_frames": len(action),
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
        "mirrored_columns": {k: list(v) for k, v in MIRRORED_COMPONENTS.items()},
        "seed": plan["seed"],
        "splits": per_split,
    }


def _split_caril(plan: dict, split: str, summary: dict, result: dict) -> dict:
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
        "steering_range_rad": float(source["steering_range_rad"]),
        "steering_range_deg": float(source.get("steering_range_deg", math.degrees(source["steering_range_rad"]))),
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


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        plan = validate(args)
    except UsageError as error:
        parser.error(str(error))
    summary = run(plan)
    print_summary(summary)
    output = plan["output"]
    print(
        f"\nwrote {output / 'train'} and {output / 'test'} (summary: {output / 'summary.json'}) "
        f"in {summary['seconds']} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
