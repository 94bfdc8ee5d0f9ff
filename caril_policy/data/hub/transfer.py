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


def pull(repo_id: str, root: Path, revision: str | None, overwrite: bool, state: str) -> int:
    created = not root.exists()
    return _exit_code(repo_id, lambda: _pull(repo_id, root, revision, overwrite, state), root if created else None)


def _exit_code(repo_id: str, work: Callable[[], None], created_root: Path | None = None) -> int:
    """0 after ``work()``, 1 with one sentence when the Hub fails it; a root it created holding nothing usable
    is removed."""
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
    finally:
        if created_root is not None and created_root.is_dir() and not any(created_root.rglob("*.parquet")):
            shutil.rmtree(created_root, ignore_errors=True)  # nothing usable came down: leave no half root
    return 0


def _push(repo_id: str, root: Path, tags: str, license: str, branch: str | None, private: bool) -> None:
    dataset = LeRobotDataset(repo_id, root=root)
    labels = TAGS + [t.strip() for t in tags.split(",") if t.strip()]
    kwargs = card_kwargs(root, repo_id, license)
    kwargs.pop("license")
    dataset.push_to_hub(branch=branch, tags=labels, license=license, private=True if private else None, **kwargs)
    print(f"pushed {root} ({dataset.meta.total_frames} frames) to https://huggingface.co/datasets/{repo_id}")


def _pull(repo_id: str, root: Path, revision: str | None, overwrite: bool, state: str) -> None:
    if state == "download" and overwrite and root.exists():
        remove_dataset_dir(root)
    dataset = LeRobotDataset(repo_id, root=root, revision=revision)
    if state == "download":
        record_pull(root, repo_id, dataset.revision)  # the revision LeRobot resolved, e.g. v3.0
    how = "already complete, loaded without downloading" if state == "complete" else "downloaded"
    print(f"{repo_id}: {dataset.meta.total_frames} frames, {dataset.meta.total_episodes} episodes at {root} ({how})")
