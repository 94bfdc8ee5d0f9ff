"""``caril-hub``: push a CARIL dataset to the Hugging Face Hub, pull one, or render its card offline.

Thin wrappers over LeRobot: ``push`` is ``LeRobotDataset(repo_id, root).push_to_hub(**card_kwargs)``
with the card body from :mod:`caril_policy.data.hub.cards` (LeRobot renders its own card template around
it, uploads everything under the root except ``images/``, ``meta/caril.json`` included, and tags the
codebase version); ``pull`` is ``LeRobotDataset(repo_id, root=...)``, which downloads the snapshot
into the root (and ``pull`` records the repo id and revision there), or loads it without any network
call when the root already holds the complete dataset that an earlier ``pull`` recorded as that repo id
(and revision, when given); any other existing root is refused, nothing is overwritten without
``--overwrite``. A download goes beside the root (``<root>.pulling``) and replaces it only once complete.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from caril_policy.cli_support import HelpFormatter, UsageError, parse_and_validate
from caril_policy.data.hub.cards import DEFAULT_LICENSE, render_dataset_card
from caril_policy.data.hub.pulls import check_pulled_from
from caril_policy.data.lerobot_io import dataset_problem, looks_like_dataset_dir
from caril_policy.data.metadata import read_caril_metadata, write_text_atomic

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
    if args.command in ("push", "pull"):
        # The command's one deferred import: LeRobot and the Hub client load after parsing (--help answers at once).
        from caril_policy.data.hub import transfer

        if args.command == "push":
            return transfer.push(args.repo_id, args.root, args.tags, args.license, args.branch, args.private)
        return transfer.pull(args.repo_id, args.root, args.revision, state)
    card = render_dataset_card(args.root, args.repo_id, args.license)
    if args.output:
        write_text_atomic(args.output, str(card))
        print(f"wrote the card of {args.root} to {args.output}")
    else:
        print(str(card))
    return 0


if __name__ == "__main__":
    sys.exit(main())
