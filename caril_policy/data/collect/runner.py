"""What ``caril-collect`` runs once its arguments are parsed and checked (:mod:`caril_policy.data.collect.cli`):
the plan (new or resumed), its episodes recorded into shards, and their aggregation into the dataset."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from lerobot.datasets.lerobot_dataset import LeRobotDataset

from caril_policy.cli_support import StoppedError
from caril_policy.data.collect.aggregation import aggregate
from caril_policy.data.collect.collection_plan import new_plan, plan_for_run
from caril_policy.data.collect.recording import record_pending
from caril_policy.data.collect.shards import Staging, is_complete_collection
from caril_policy.data.lerobot_io import remove_dataset_dir
from caril_policy.data.metadata import read_caril_metadata
from caril_policy.executor import Executor


def collect(
    config: dict[str, Any],
    staging: Staging,
    output: Path,
    overwrite: bool,
    resume: bool,
    argv: list[str],
    executor: Executor,
) -> int:
    """Record the collection ``config`` into ``output`` (``argv``: the command line, kept in the plan)."""
    if overwrite:
        if output.exists() and any(output.iterdir()):
            remove_dataset_dir(output)
        if staging.root.exists():
            staging.remove()
    if resume and is_complete_collection(output):
        staging.remove()
        print(f"{output} is already complete; removed the leftover staging directory {staging.root}")
        return 0
    if resume:
        staging.clean_for_resume()
        plan = staging.read_plan()
    else:
        plan = new_plan(config, staging, argv)
    plan = plan_for_run(plan, config)
    what = (
        f"{config['scenarios']} scenarios 0-{config['episodes_per_route'] - 1}"
        if config["scenarios"]
        else f"{', '.join(config['towns'])} x {', '.join(config['routes'])} x {config['episodes_per_route']}"
    )
    print(
        f"collecting {len(plan['episodes'])} episodes ({what}) at "
        f"{config['image_size'][0]}x{config['image_size'][1]}, steering range "
        f"{plan['steering_range_deg']:g} deg, {executor.describe(config['workers'])}; staging in {staging.root}"
    )
    try:
        recording = record_pending(plan, staging, config["workers"], executor=executor)
    except KeyboardInterrupt:
        done = len(staging.finished())
        print(
            f"\ninterrupted: {done} of {len(plan['episodes'])} episodes are recorded in {staging.root}; "
            f"rerun the same command with --resume to finish",
            file=sys.stderr,
        )
        return 130
    except StoppedError as error:  # a lost worker: one sentence (cli_support.run_command)
        done = len(staging.finished())
        raise StoppedError(
            f"{error}; the {done} finished episodes stay in {staging.root}: rerun the same command with --resume to "
            "finish"
        ) from error
    except Exception:
        done = len(staging.finished())
        print(
            f"\nrecording failed; the {done} finished episodes stay in {staging.root} "
            "(rerun the same command with --resume once the cause is fixed)",
            file=sys.stderr,
        )
        raise
    caril = aggregate(plan, staging, output, recording)
    print(
        f"wrote {caril['frames']} frames in {caril['episodes']} episodes to {output} "
        f"(repo id {plan['repo_id']}); steering range {caril['steering_range_deg']:g} deg, "
        f"label scale {caril['steering_scale']:g} (clips {caril['saturated_share']['chosen_scale']:.1%} of labels; "
        f"the paper's x4 would clip {caril['saturated_share']['paper_scale_4']:.1%}); "
        f"class histogram {caril['class_histogram']}; aggregation {caril['aggregation_seconds']:.1f} s; "
        f"metadata in {output / 'meta' / 'caril.json'}"
    )
    return 0


def load_collected(root: Path, repo_id: str | None = None):
    """The dataset at ``root`` and its CARIL metadata (convenience for notebooks and tests)."""
    return LeRobotDataset(repo_id or f"local/{Path(root).name}", root=root), read_caril_metadata(root)
