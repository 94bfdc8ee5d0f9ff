"""``caril-hub``: push a CARIL dataset to the Hugging Face Hub, pull one, or render its card offline.

Thin wrappers over LeRobot: ``push`` is ``LeRobotDataset(repo_id, root).push_to_hub(**card_kwargs)``
with the card body from :mod:`caril_policy.data.hub.cards` (LeRobot renders its own card template around
it, uploads everything under the root except ``images/``, ``meta/caril.json`` included, and tags the
codebase version); ``pull`` is ``LeRobotDataset(repo_id, root=...)``, which downloads the snapshot
into the root (and ``pull`` records the repo id and revision there), or loads it without any network
call when the root already holds the complete dataset that an earlier ``pull`` recorded as that repo id
(and revision, when given); any other existing root is refused, nothing is overwritten without
``--overwrite``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from caril_policy.cli_support import HelpFormatter, UsageError, parse_and_validate
from caril_policy.data.hub.cards import DEFAULT_LICENSE, TAGS, card_kwargs, render_dataset_card
from caril_policy.data.lerobot_io import dataset_problem, looks_like_dataset_dir, remove_dataset_dir
from caril_policy.data.metadata import read_caril_metadata, write_text_atomic

# What ``pull`` downloaded into a root, kept beside huggingface_hub's own download records (never uploaded).
PULL_RECORD = ".cache/huggingface/caril-hub-pull.json"

# Hub license identifiers accepted by --license (https://huggingface.co/docs/hub/repositories-licenses).
LICENSES = (
    "apache-2.0",
    "mit",
    "cc-by-4.0",
    "cc-by-sa-4.0",
    "cc-by-nc-4.0",
    "cc-by-nc-sa-4.0",
    "cc0-1.0",
    "odc-by",
    "odbl",
    "pddl",
    "openrail",
    "other",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="caril-hub",
        description="Publish CARIL datasets on the Hugging Face Hub (LeRobot's push_to_hub / download).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="{push,pull,card}")

    push = sub.add_parser(
        "push",
        help="upload a local dataset with a card filled with its numbers",
        description="Upload the dataset at --root to the Hub repo --repo-id (dataset repo), with a card "
        "rendered from caril_policy/data/hub/caril_dataset_card.md and LeRobot's card template.",
        formatter_class=HelpFormatter,
    )
    push.add_argument("--root", required=True, type=Path, help="local dataset root")
    push.add_argument("--repo-id", required=True, help="Hub dataset repo, user/name")
    push.add_argument("--private", action="store_true", help="create the repo as private")
    add_license_argument(push)
    push.add_argument("--branch", default=None, help="push to this branch (created if needed)")
    push.add_argument("--tags", default="", help="extra comma-separated card tags")

    pull = sub.add_parser(
        "pull",
        help="download a dataset into a local root",
        description="Download the Hub dataset --repo-id into --root with LeRobot (no network when --root "
        "already holds the complete dataset).",
        formatter_class=HelpFormatter,
    )
    pull.add_argument("--repo-id", required=True, help="Hub dataset repo, user/name")
    pull.add_argument("--root", required=True, type=Path, help="local directory to download into")
    pull.add_argument("--revision", default=None, help="branch, tag or commit (default: LeRobot's codebase version)")
    pull.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --root")

    card = sub.add_parser(
        "card",
        help="render the dataset card offline (what push would upload as README.md)",
        formatter_class=HelpFormatter,
    )
    card.add_argument("--root", required=True, type=Path, help="local dataset root")
    card.add_argument("--repo-id", default=None, help="repo id shown in the card (default: local/<root name>)")
    add_license_argument(card)
    card.add_argument("--output", type=Path, default=None, help="write the card here (default: print it)")
    return parser


def add_license_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--license",
        default=DEFAULT_LICENSE,
        choices=LICENSES,
        metavar="LICENSE",
        help="card license: " + ", ".join(LICENSES),
    )


def check_repo_id(repo_id: str) -> None:
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    if repo_id.count("/") != 1 or not all(repo_id.split("/")):
        raise UsageError(f"--repo-id must look like user/name, got {repo_id!r}")
    try:
        validate_repo_id(repo_id)
    except HFValidationError as error:
        raise UsageError(f"--repo-id {repo_id!r} is not a valid Hub repo id: {error}") from None


def check_dataset_root(root: Path) -> None:
    problem = dataset_problem(root)
    if problem:
        raise UsageError(f"--root: {problem}")
    try:
        read_caril_metadata(root)
    except (FileNotFoundError, ValueError) as error:
        raise UsageError(f"--root: {error}") from None


def hub_token() -> str | None:
    from huggingface_hub import get_token

    return get_token()


def validate_push(args: argparse.Namespace) -> None:
    check_repo_id(args.repo_id)
    check_dataset_root(args.root)
    if hub_token() is None:
        raise UsageError("not logged in to the Hugging Face Hub: run `hf auth login` or set HF_TOKEN, then push again")


def validate_pull(args: argparse.Namespace) -> str:
    """``"download"`` or ``"complete"`` (the root already holds the whole dataset, pulled from --repo-id)."""
    check_repo_id(args.repo_id)
    root: Path = args.root
    if root.exists() and not root.is_dir():
        raise UsageError(f"--root {root} is a file")
    if args.overwrite:
        if root.exists() and any(root.iterdir()) and not looks_like_dataset_dir(root):
            raise UsageError(f"--root {root} exists and is not a LeRobot dataset; refusing to replace it")
        return "download"
    if root.exists() and any(root.iterdir()):
        if dataset_problem(root) is not None:
            raise UsageError(
                f"--root {root} exists and is not a complete dataset ({dataset_problem(root)}); "
                "pass --overwrite to replace it or choose another root"
            )
        check_pulled_from(root, args.repo_id, args.revision)
        return "complete"
    return "download"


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


def push(args: argparse.Namespace) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset(args.repo_id, root=args.root)
    tags = TAGS + [t.strip() for t in args.tags.split(",") if t.strip()]
    kwargs = card_kwargs(args.root, args.repo_id, args.license)
    kwargs.pop("license")
    dataset.push_to_hub(
        branch=args.branch, tags=tags, license=args.license, private=True if args.private else None, **kwargs
    )
    print(f"pushed {args.root} ({dataset.meta.total_frames} frames) to https://huggingface.co/datasets/{args.repo_id}")


def pull(args: argparse.Namespace, state: str) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if state == "download" and args.overwrite and args.root.exists():
        remove_dataset_dir(args.root)
    dataset = LeRobotDataset(args.repo_id, root=args.root, revision=args.revision)
    if state == "download":
        record_pull(args.root, args.repo_id, dataset.revision)  # the revision LeRobot resolved, e.g. v3.0
    how = "already complete, loaded without downloading" if state == "complete" else "downloaded"
    print(
        f"{args.repo_id}: {dataset.meta.total_frames} frames, {dataset.meta.total_episodes} episodes at "
        f"{args.root} ({how})"
    )


def validate(args: argparse.Namespace) -> str | None:
    """The checks of ``args.command``; for ``pull``, the state :func:`validate_pull` found."""
    if args.command == "push":
        validate_push(args)
    elif args.command == "pull":
        return validate_pull(args)
    else:
        check_dataset_root(args.root)
        if args.repo_id:
            check_repo_id(args.repo_id)
    return None


def main(argv: list[str] | None = None) -> int:
    args, state = parse_and_validate(build_parser(), argv, validate)

    from huggingface_hub.errors import (
        HfHubHTTPError,
        LocalEntryNotFoundError,
        OfflineModeIsEnabled,
        RepositoryNotFoundError,
    )

    created = args.command == "pull" and not args.root.exists()
    try:
        if args.command == "push":
            push(args)
        elif args.command == "pull":
            pull(args, state)
    except RepositoryNotFoundError:
        print(
            f"caril-hub: {args.repo_id} not found on the Hub (or private: log in with `hf auth login`)", file=sys.stderr
        )
        return 1
    except (LocalEntryNotFoundError, OfflineModeIsEnabled, ConnectionError) as error:
        print(f"caril-hub: cannot reach the Hub (offline?): {error}", file=sys.stderr)
        return 1
    except HfHubHTTPError as error:
        print(f"caril-hub: the Hub refused the request: {error}", file=sys.stderr)
        return 1
    finally:
        if created and args.root.is_dir() and not any(args.root.rglob("*.parquet")):
            shutil.rmtree(args.root, ignore_errors=True)  # nothing usable came down: leave no half root
    if args.command == "card":
        card = render_dataset_card(args.root, args.repo_id, args.license)
        if args.output:
            write_text_atomic(args.output, str(card))
            print(f"wrote the card of {args.root} to {args.output}")
        else:
            print(str(card))
    return 0


if __name__ == "__main__":
    sys.exit(main())
