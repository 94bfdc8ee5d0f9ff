"""``python -m caril_policy.data.adopt DATASET --source ORIGINAL``: write a CARIL record back into a dataset.

LeRobot's dataset tools (``lerobot-edit-dataset``) write their output without ``meta/caril.json``. Datasets
written by this version carry what the policy needs in ``meta/info.json`` too, so their edited copies train
as they are (see :mod:`caril_policy.caril_metadata`); one written before that, edited, is refused by training
until this command gives it the record of the dataset it was made from: the source's steering scale and
range, world and collection settings, with the edited dataset's own frame and episode counts and an
``adopted_from`` note. The source's label statistics describe other frames and are not copied. An edited
copy that kept its record in ``meta/info.json`` can be adopted too (``caril-hub card`` wants the full
``meta/caril.json``), from a source with the same record.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from caril_policy.caril_metadata import (
    CARIL_META_FILE,
    INFO_FILE,
    RECORD_KEYS,
    caril_metadata_path,
    read_caril_metadata,
    read_dataset_record,
    write_caril_metadata,
)
from caril_policy.cli_support import HelpFormatter, UsageError, parse_and_validate
from caril_policy.data.lerobot_io import dataset_problem

# What describes the recording rather than its frames: copied from the source's meta/caril.json.
KEPT_KEYS = (*RECORD_KEYS, "format", "kind", "steering_range_deg", "camera", "image_size", "num_bins", "collection")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m caril_policy.data.adopt",
        description=(
            "Give DATASET (a copy LeRobot's dataset tools made, e.g. lerobot-edit-dataset delete_episodes) the CARIL "
            f"record of the dataset it was made from: its {CARIL_META_FILE} and the copy in {INFO_FILE}."
        ),
        formatter_class=HelpFormatter,
    )
    parser.add_argument("dataset", type=Path, help="root of the edited LeRobotDataset")
    parser.add_argument("--source", required=True, type=Path, help="root of the dataset it was made from")
    return parser


def validate(args: argparse.Namespace) -> dict[str, Any]:
    for flag, root in (("DATASET", args.dataset), ("--source", args.source)):
        problem = dataset_problem(root)
        if problem:
            raise UsageError(f"{flag}: {problem}")
    try:
        record = read_dataset_record(args.source)
        present = read_dataset_record(args.dataset)
    except ValueError as error:
        raise UsageError(str(error)) from None
    if record is None:
        raise UsageError(f"--source {args.source} holds no CARIL record ({CARIL_META_FILE} or {INFO_FILE})")
    if caril_metadata_path(args.dataset).is_file():
        raise UsageError(f"DATASET {args.dataset} already has its {CARIL_META_FILE}; nothing to adopt")
    if present is not None and any(present.get(key) != record.get(key) for key in RECORD_KEYS):
        raise UsageError(
            f"DATASET {args.dataset}'s record in {INFO_FILE} differs from --source's: it was not made from "
            f"{args.source}"
        )
    info, source_info = (json.loads((root / INFO_FILE).read_text()) for root in (args.dataset, args.source))
    if info.get("fps") != source_info.get("fps"):
        raise UsageError(f"DATASET has fps {info.get('fps')}, --source {source_info.get('fps')}: not made from it")
    action, source_action = (i["features"].get("action") or {} for i in (info, source_info))
    for key in ("dtype", "shape", "names"):
        if action.get(key) != source_action.get(key):
            raise UsageError(
                f"DATASET's action {key} is {action.get(key)}, --source's {source_action.get(key)}: not made from it"
            )
    source_meta = read_caril_metadata(args.source) if caril_metadata_path(args.source).is_file() else record
    meta = {key: source_meta[key] for key in KEPT_KEYS if key in source_meta}
    meta |= {
        "frames": info["total_frames"],
        "episodes": info["total_episodes"],
        "adopted_from": {
            "root": str(args.source.resolve()),
            "frames": source_info["total_frames"],
            "episodes": source_info["total_episodes"],
        },
    }
    return {"dataset": args.dataset, "source": args.source, "meta": meta}


def main(argv: list[str] | None = None) -> int:
    _, plan = parse_and_validate(build_parser(), argv, validate)
    path = write_caril_metadata(plan["dataset"], plan["meta"])
    meta = plan["meta"]
    print(
        f"wrote {path} and the record in {plan['dataset'] / INFO_FILE}: steering_scale {meta['steering_scale']}, "
        f"steering_range_rad {meta['steering_range_rad']} (from {plan['source']})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
