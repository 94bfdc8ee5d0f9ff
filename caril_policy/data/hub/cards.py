"""Dataset cards for CARIL datasets, filled with each dataset's real numbers, through LeRobot's card.

The template ``caril_dataset_card.md`` (jinja, shipped in the package beside this module) is rendered
with the numbers of ``meta/info.json`` and ``meta/caril.json`` into the ``dataset_description`` of
LeRobot's own ``card_template.md`` (``lerobot.datasets.utils.create_lerobot_dataset_card``), which adds
the YAML header (license, tags, ``task_categories: robotics``, the parquet config), the ``info.json``
structure, the paper and the citation. :func:`card_kwargs` gives the same keyword arguments to
``LeRobotDataset.push_to_hub(**card_kwargs)``, so the pushed card is LeRobot's card with our body.
Everything here works offline.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jinja2

from caril_policy.data.metadata import COLUMN_DOCS, camera_keys, read_caril_metadata

TEMPLATE_NAME = "caril_dataset_card.md"
TEMPLATE_DIR = Path(__file__).resolve().parent
DEFAULT_LICENSE = "apache-2.0"
PAPER = "CARIL: Confidence-Aware Regression in Imitation Learning for Autonomous Driving (Delavari, Khalil, Kwon)"
CITATION_BIBTEX = """@misc{delavari_caril,
  title  = {{CARIL}: Confidence-Aware Regression in Imitation Learning for Autonomous Driving},
  author = {Delavari, Elahe and Khalil, Aws and Kwon, Jaerock},
  note   = {University of Michigan-Dearborn}
}"""
TAGS = ["caril", "imitation-learning", "autonomous-driving", "steering", "highway-env"]
LEROBOT_DEFAULTS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def _template(template_dir: Path | None = None) -> jinja2.Template:
    directory = Path(template_dir or TEMPLATE_DIR)
    path = directory / TEMPLATE_NAME
    if not path.is_file():
        raise FileNotFoundError(f"dataset card template {path} not found")
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(directory), undefined=jinja2.StrictUndefined, keep_trailing_newline=True
    )
    return env.get_template(TEMPLATE_NAME)


def card_context(root: Path, repo_id: str, license: str = DEFAULT_LICENSE) -> dict[str, Any]:
    """The numbers the card shows, read from the dataset at ``root``."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    from caril_policy.steering import bin_edges

    root = Path(root)
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    caril = read_caril_metadata(root)
    features = meta.features
    image_keys = camera_keys(features)
    kind = caril.get("kind", "raw")
    histogram = caril.get("class_histogram") or []
    num_bins = int(caril.get("num_bins", len(histogram) or 11))
    edges = [float(e) for e in bin_edges(num_bins)]
    classes = [
        {
            "index": i,
            "range": f"{edges[i]:+.2f}..{edges[i + 1]:+.2f}",
            "count": histogram[i] if i < len(histogram) else 0,
        }
        for i in range(num_bins)
    ]
    columns = [
        {
            "name": key,
            "dtype": ft["dtype"],
            "shape": "x".join(str(s) for s in ft["shape"]),
            "doc": COLUMN_DOCS.get(key)
            or ("camera frame: the policy input" if key in image_keys else "LeRobot bookkeeping"),
        }
        for key, ft in features.items()
        if key not in LEROBOT_DEFAULTS
    ]
    image_key = image_keys[0] if image_keys else "observation.images.front"
    image_size = list(features[image_key]["shape"][:2]) if image_keys else caril.get("image_size", [0, 0])
    split = caril.get("split")
    prep = caril.get("preprocessing", {})
    collection = caril.get("collection") or (caril.get("source") or {}).get("collection") or {}
    context = {
        "title": "CARIL driving demonstrations" + (f", {split} split" if split else ""),
        "kind": kind,
        "kind_text": ("raw recording (caril-collect)" if kind == "raw" else f"prepared {split} split (caril-prepare)"),
        "repo_id": repo_id,
        "license": license,
        "frames": meta.total_frames,
        "episodes": meta.total_episodes,
        "towns": caril.get("towns", []),
        "routes": caril.get("routes", []),
        "image_key": image_key,
        "image_size": image_size,
        "storage": "MP4 video" if image_keys and features[image_key]["dtype"] == "video" else "PNG inside parquet",
        "fps": meta.fps,
        "steering_range_rad": float(caril["steering_range_rad"]),
        "steering_range_deg": float(caril.get("steering_range_deg", 0.0))
        or float(caril["steering_range_rad"]) * 57.29577951308232,
        "steering_scale": caril["steering_scale"],
        "saturated": caril.get("saturated_share") or {"chosen_scale": float("nan"), "paper_scale_4": float("nan")},
        "num_bins": num_bins,
        "classes": classes,
        "histogram_before": caril.get("class_histogram_before"),
        "quantiles": caril.get("label_quantiles") or None,
        "columns": columns,
        "collection": collection,
        "outcomes": caril.get("outcomes", {"goal_reached": "?", "off_road": "?", "truncated": "?"}),
        "range_rule": (caril.get("steering_range_choice") or {}).get("rule", "given on the command line"),
        "scale_rule": (caril.get("steering_scale_choice") or {}).get("rule", "given on the command line"),
        "command": collection.get("command") or "(not recorded)",
        "source_repo_id": (caril.get("source") or {}).get("repo_id", "?"),
        "source_frames": (caril.get("source") or {}).get("frames", "?"),
        "source_episodes": (caril.get("source") or {}).get("episodes", "?"),
        "caps": ", ".join(f"{t}: {c}" for t, c in (prep.get("caps_per_town") or {}).items()) or "?",
        "cap_rule": prep.get("max_per_bin_rule", "?"),
        "drop_saturated": prep.get("drop_saturated", False),
        "train_towns": prep.get("train_towns", []),
        "split_towns": prep.get("split_towns", []),
        "test_fraction": prep.get("test_fraction", 0.0),
        "flipped": prep.get("flipped", False),
        "pct": lambda share: "n/a" if share is None or share != share else f"{100 * float(share):.1f}%",
    }
    return context


def render_description(
    root: Path, repo_id: str, license: str = DEFAULT_LICENSE, template_dir: Path | None = None
) -> str:
    """Our card body (markdown) for the dataset at ``root``."""
    return _template(template_dir).render(**card_context(root, repo_id, license)).strip() + "\n"


def card_kwargs(root: Path, repo_id: str, license: str = DEFAULT_LICENSE, template_dir: Path | None = None) -> dict:
    """Keyword arguments for LeRobot's ``create_lerobot_dataset_card`` / ``push_to_hub``."""
    return {
        "dataset_description": render_description(root, repo_id, license, template_dir),
        "license": license,
        "paper": PAPER,
        "citation_bibtex": CITATION_BIBTEX,
        "url": f"https://huggingface.co/datasets/{repo_id}",
    }


def render_dataset_card(
    root: Path, repo_id: str | None = None, license: str = DEFAULT_LICENSE, template_dir: Path | None = None
):
    """The full ``DatasetCard`` (``str(card)`` is the README) LeRobot would push for this dataset."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.utils import create_lerobot_dataset_card

    root = Path(root)
    repo_id = repo_id or f"local/{root.resolve().name}"
    kwargs = card_kwargs(root, repo_id, license, template_dir)
    info = LeRobotDatasetMetadata(repo_id, root=root).info
    return create_lerobot_dataset_card(tags=TAGS, dataset_info=info, repo_id=repo_id, **kwargs)
