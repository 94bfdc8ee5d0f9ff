"""What ``caril-hub push`` and ``pull`` run once their arguments are checked (:mod:`caril_policy.data.hub.cli`):
LeRobot's ``push_to_hub`` and download, a failure of the Hub ending in one sentence and exit code 1."""

from __future__ import annotations

import shutil
import sys
from collections.abc import Callable
from pathlib import Path

from huggingface_hub.errors import (
    HfHubHTTPError,
    LocalEntryNotFoundError,
    OfflineModeIsEnabled,
    RepositoryNotFoundError,
)
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from caril_policy.data.hub.cards import TAGS, card_kwargs
from caril_policy.data.hub.pulls import record_pull
from caril_policy.data.lerobot_io import remove_dataset_dir


def push(repo_id: str, root: Path, tags: str, license: str, branch: str | None, private: bool) -> int:
    return _exit_code(repo_id, lambda: _push(repo_id, root, tags, license, branch, private))


def pull(repo_id: str, root: Path, revision: str | None, state: str) -> int:
    return _exit_code(repo_id, lambda: _pull(repo_id, root, revision, state))


def _exit_code(repo_id: str, work: Callable[[], None]) -> int:
    """0 after ``work()``, 1 with one sentence when the Hub fails it."""
    try:
        work()
    except RepositoryNotFoundError:
        print(f"caril-hub: {repo_id} not found on the Hub (or private: log in with `hf auth login`)", file=sys.stderr)
        return 1
    except (LocalEntryNotFoundError, OfflineModeIsEnabled, ConnectionError) as error:
        print(f"caril-hub: cannot reach the Hub (offline?): {error}", file=sys.stderr)
        return 1
    except HfHubHTTPError as error:
        print(f"caril-hub: the Hub refused the request: {error}", file=sys.stderr)
        return 1
    return 0


def _push(repo_id: str, root: Path, tags: str, license: str, branch: str | None, private: bool) -> None:
    dataset = LeRobotDataset(repo_id, root=root)
    labels = TAGS + [t.strip() for t in tags.split(",") if t.strip()]
    kwargs = card_kwargs(root, repo_id, license)
    kwargs.pop("license")
    dataset.push_to_hub(branch=branch, tags=labels, license=license, private=True if private else None, **kwargs)
    print(f"pushed {root} ({dataset.meta.total_frames} frames) to https://huggingface.co/datasets/{repo_id}")


def staging_root(root: Path) -> Path:
    """Where ``pull`` downloads before the dataset replaces ``root``."""
    return Path(root).with_name(Path(root).name + ".pulling")


def _pull(repo_id: str, root: Path, revision: str | None, state: str) -> None:
    """Load a complete root, or download beside it (:func:`staging_root`) and swap the download in once it is
    complete: a failed download (offline, a wrong repo id) leaves the root as it was and nothing beside it."""
    if state == "complete":
        dataset = LeRobotDataset(repo_id, root=root, revision=revision)
    else:
        staging = staging_root(root)
        shutil.rmtree(staging, ignore_errors=True)  # a killed pull's leftovers
        try:
            dataset = LeRobotDataset(repo_id, root=staging, revision=revision)
            record_pull(staging, repo_id, dataset.revision)  # the revision LeRobot resolved, e.g. v3.0
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        remove_dataset_dir(root)  # the old dataset (or an empty directory) goes only now
        staging.rename(root)
    how = "already complete, loaded without downloading" if state == "complete" else "downloaded"
    print(f"{repo_id}: {dataset.meta.total_frames} frames, {dataset.meta.total_episodes} episodes at {root} ({how})")
