"""Which Hub dataset (repo id and revision) a local root was pulled into by ``caril-hub pull``: written by the
pull, checked before a later pull loads that root without downloading."""

from __future__ import annotations

import json
from pathlib import Path

from caril_policy.cli_support import UsageError

# What ``pull`` downloaded into a root, kept beside huggingface_hub's own download records (never uploaded).
PULL_RECORD = ".cache/huggingface/caril-hub-pull.json"


def pull_record_path(root: Path) -> Path:
    return Path(root) / PULL_RECORD


def record_pull(root: Path, repo_id: str, revision: str) -> None:
    """Record that ``root`` holds ``repo_id`` at ``revision`` as pulled from the Hub."""
    path = pull_record_path(root)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"repo_id": repo_id, "revision": revision}) + "\n")


def check_pulled_from(root: Path, repo_id: str, revision: str | None) -> None:
    """Refuse a complete ``root`` unless ``pull`` downloaded ``repo_id`` into it (at ``revision`` when given)."""
    replace = f"pass --overwrite to replace it with {repo_id}, or choose another --root"
    path = pull_record_path(root)
    try:
        record = json.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(
            f"--root {root} already holds a dataset that caril-hub did not pull (no {PULL_RECORD}), so it may not "
            f"be {repo_id}; {replace}"
        ) from None
    except (OSError, json.JSONDecodeError) as error:
        raise UsageError(f"--root {root}: {path} is unreadable ({error}); {replace}") from None
    if record.get("repo_id") != repo_id:
        raise UsageError(f"--root {root} holds {record.get('repo_id')}, not {repo_id}; {replace}")
    if revision is not None and record.get("revision") != revision:
        raise UsageError(
            f"--root {root} holds {repo_id} at revision {record.get('revision')}, not {revision}; "
            "pass --overwrite to download that revision, or choose another --root"
        )
