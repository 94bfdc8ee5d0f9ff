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

Datasets of a robot's shape (LeRobot's EarthRover: a 2-D action, a state, several cameras): the steering
is the ``--steering-action`` dimension of the action (balanced on, and alone negated in a mirrored copy;
every camera is mirrored); a dataset with ``observation.state`` is refused unless ``--flip none``, since which
state values change sign in a mirrored world is the robot's to say. A dataset CARIL did not record (no
record in ``meta/caril.json`` or ``meta/info.json``; ``lerobot-record``'s) gets its steering scale chosen from
its steering labels (``choose_steering_scale``), no steering range and no world, and an episode whose task
is not a caril-collect task string is in the town named by its task.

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
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

from caril_policy.caril_metadata import check_not_a_stripped_caril_dataset, read_dataset_record
from caril_policy.cli_support import HelpFormatter, UsageError, parse_and_validate
from caril_policy.data.lerobot_io import dataset_problem, read_columns
from caril_policy.data.metadata import (
    ACTION_KEY,
    DEFAULT_NUM_BINS,
    MIRRORED_COMPONENTS,
    STATE_KEY,
    camera_keys,
    parse_task,
    provenance_features,
)
from caril_policy.data.prepare.prepare_summary import print_summary
from caril_policy.data.prepare.split_writer import SPLITS

DEFAULT_TRAIN_TOWNS = ("town_a",)
DEFAULT_SPLIT_TOWNS = ("town_b",)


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
        "--steering-action",
        default=None,
        help="the steering dimension of a multi-dimensional action, by its name in the action feature's names "
        "(e.g. angular_velocity for LeRobot's EarthRover robot); only it is balanced on and negated when mirrored",
    )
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
        source_caril = read_dataset_record(args.input)
        if source_caril is None:  # a dataset of another recorder (lerobot-record), or a stripped CARIL one
            check_not_a_stripped_caril_dataset(args.input)
    except ValueError as error:
        raise UsageError(f"--input: {error}") from None
    if source_caril is not None and source_caril.get("kind") == "prepared":
        raise UsageError(f"--input {args.input} is already a prepared split; pass the raw dataset")

    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    repo_id = args.repo_id or f"local/{args.input.resolve().name}"
    meta = LeRobotDatasetMetadata(repo_id, root=args.input)
    features = meta.features
    cameras = camera_keys(features)
    if not cameras:
        raise UsageError(f"--input {args.input} has no image feature")
    steering_action = args.steering_action or (source_caril or {}).get("steering_action")
    steering_index = _steering_index(args.input, features.get(ACTION_KEY), steering_action)
    if any(key in features for key in provenance_features()):
        raise UsageError(f"--input {args.input} already has provenance columns: it is a prepared dataset")
    if args.flip != "none" and STATE_KEY in features:
        raise UsageError(
            f"--flip {args.flip}: --input {args.input} has an observation.state, and which of its values change "
            "sign in a mirrored world (lateral acceleration, yaw rate, heading, ...) is the robot's to say; "
            "pass --flip none"
        )

    episode_towns: dict[int, str] = {}
    episode_tasks: dict[int, str] = {}
    episode_routes: dict[int, str] = {}
    for index, tasks in zip(meta.episodes["episode_index"], meta.episodes["tasks"], strict=True):
        if len(tasks) != 1:
            raise UsageError(f"--input: episode {index} has {len(tasks)} tasks; a CARIL episode has one")
        try:
            town, route = parse_task(tasks[0])
        except ValueError as error:
            if source_caril is not None:
                raise UsageError(f"--input: episode {index}: {error}") from None
            town, route = _task_town(tasks[0]), ""  # another recorder's task: the task is the town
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

    if source_caril is None:
        source_caril = _chosen_record(args.input, steering_index, steering_action)
    elif steering_action is not None:
        source_caril = {**source_caril, "steering_action": steering_action}
    base_repo_id = args.output_repo_id or f"{repo_id}_prepared"
    return {
        "steering_index": steering_index,
        "mirrored_components": {**MIRRORED_COMPONENTS, ACTION_KEY: (steering_index,)},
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


def _steering_index(root: Path, action: dict | None, steering_action: str | None) -> int:
    """The position of the steering in the ``action`` feature: 0 for a 1-D action, else ``--steering-action``'s."""
    if action is None or len(action["shape"]) != 1:
        raise UsageError(f"--input {root} needs an 'action' vector feature holding the steering")
    names = list(action.get("names") or [])
    if steering_action is None:
        if tuple(action["shape"]) != (1,):
            raise UsageError(
                f"--input {root} has a {action['shape'][0]}-dimensional action ({', '.join(map(str, names))}); name "
                "its steering with --steering-action <name>"
            )
        return 0
    if steering_action not in names:
        raise UsageError(
            f"--steering-action {steering_action} is not a dimension of --input's action; its dimensions: "
            f"{', '.join(map(str, names)) or 'unnamed'}"
        )
    return names.index(steering_action)


def _task_town(task: str) -> str:
    """The town name of an episode whose task is not a CARIL one: its task, letters, digits, '_' and '-' kept."""
    return re.sub(r"[^A-Za-z0-9_\-]+", "_", task.strip()).strip("_") or "task"


def _chosen_record(root: Path, steering_index: int, steering_action: str | None) -> dict[str, Any]:
    """The record of a dataset CARIL did not record: the steering scale chosen from its labels as caril-collect
    chooses it (:func:`~caril_policy.steering.choose_steering_scale`), no steering range (its steering need not
    be an angle), no world."""
    import torch

    from caril_policy.steering import choose_steering_scale

    action = read_columns(root, [ACTION_KEY])[ACTION_KEY]
    steering = np.asarray(action.tolist(), dtype=np.float32).reshape(len(action), -1)[:, steering_index]
    return {
        "kind": "adopted",
        "steering_scale": choose_steering_scale(torch.from_numpy(steering)),
        "steering_scale_rule": "caril-prepare: the largest candidate scale clipping at most 2% of the labels",
        "steering_range_rad": None,
        "steering_action": steering_action,
    }


def _is_prepare_output(path: Path) -> bool:
    return (path / "summary.json").is_file() or all((path / split / "meta" / "info.json").is_file() for split in SPLITS)


def main(argv: list[str] | None = None) -> int:
    _, plan = parse_and_validate(build_parser(), argv, validate)
    # The command's one deferred import: torch and LeRobot's writer load after parsing (--help answers at once).
    from caril_policy.data.prepare.runner import prepare

    summary = prepare(plan)
    print_summary(summary)
    output = plan["output"]
    print(
        f"\nwrote {output / 'train'} and {output / 'test'} (summary: {output / 'summary.json'}) "
        f"in {summary['seconds']} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
