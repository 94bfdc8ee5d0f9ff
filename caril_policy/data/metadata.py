"""Dataset conventions shared by ``caril-collect``, ``caril-prepare``, the cards and the policy.

Schema of a raw CARIL dataset (LeRobotDataset v3; the camera stored as PNG inside parquet, or as MP4
video with ``caril-collect --storage video``):

================================  =======  =======  ===============================================
column                            dtype    shape    meaning
================================  =======  =======  ===============================================
``observation.images.<camera>``   image    (H,W,3)  the camera frame: the only policy input
``action``                        float32  (1,)     expert steering at the visited state (the label),
                                                    ACTION units (angle / steering range, [-1, 1])
``executed_action``               float32  (1,)     what was executed: label + OU noise, clipped
``ground_truth.pose``             float32  (3,)     x, y (m), heading (rad) of the ego vehicle
``ground_truth.lane``             float32  (2,)     lateral offset (m), heading error (rad)
``ground_truth.progress``         float32  (2,)     progress along the route (m), progress fraction
``ground_truth.expert_steering``  float32  (1,)     expert steering angle in radians (not clipped)
================================  =======  =======  ===============================================

plus LeRobot's own ``timestamp``, ``frame_index``, ``episode_index``, ``index``, ``task_index``.
Only ``observation.*`` keys reach a policy and only ``action*`` keys become its targets
(``lerobot.utils.feature_utils.dataset_to_policy_features``), so no other column may start with
``observation.`` or ``action``: the ground truth is there for analysis, never as an input.

Prepared datasets (``caril-prepare``) add provenance columns:
``source.episode_index`` (int64), ``source.frame_index`` (int64), ``source.flipped`` (bool).

Steering is stored in ACTION units everywhere; the label scale is applied by the policy and only
recorded, in ``meta/caril.json`` (read and written by :mod:`caril_policy.caril_metadata`, re-exported
here with the rest of the data layer's schema).
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from caril_policy.caril_metadata import (  # noqa: F401  (re-exported: the data layer's schema)
    CARIL_META_FILE,
    CARIL_META_FORMAT,
    caril_metadata_path,
    read_caril_metadata,
    write_caril_metadata,
    write_text_atomic,
)

DEFAULT_NUM_BINS = 11
PAPER_SCALE = 4.0

IMAGE_KEY_PREFIX = "observation.images."
ACTION_KEY = "action"
STATE_KEY = "observation.state"
EXECUTED_ACTION_KEY = "executed_action"
POSE_KEY = "ground_truth.pose"
LANE_KEY = "ground_truth.lane"
PROGRESS_KEY = "ground_truth.progress"
EXPERT_STEERING_KEY = "ground_truth.expert_steering"
SOURCE_EPISODE_KEY = "source.episode_index"
SOURCE_FRAME_KEY = "source.frame_index"
SOURCE_FLIPPED_KEY = "source.flipped"
DAGGER_ROUND_KEY = "dagger.round"
DAGGER_SCORE_KEY = "dagger.score"
DAGGER_EXPERT_KEY = "dagger.expert_driving"

# How the camera is stored -> LeRobot's feature dtype: PNG inside parquet, or MP4 (LeRobot's encoder).
STORAGES = {"png": "image", "video": "video"}

QUANTILES = (0.01, 0.05, 0.10, 0.25, 0.50, 0.75, 0.90, 0.95, 0.99)

# What each non-image column means; written into meta/caril.json and the dataset card.
COLUMN_DOCS: dict[str, str] = {
    ACTION_KEY: "expert steering label at the visited state, action units ([-1, 1], angle / steering range)",
    EXECUTED_ACTION_KEY: "steering actually executed: label + Ornstein-Uhlenbeck noise, clipped to [-1, 1]",
    POSE_KEY: "ego pose: x (m), y (m), heading (rad)",
    LANE_KEY: "lateral offset from the lane centre (m), heading error to the lane (rad)",
    PROGRESS_KEY: "distance driven along the route (m), fraction of the route completed",
    EXPERT_STEERING_KEY: "expert steering angle in radians at the visited state (before clipping)",
    SOURCE_EPISODE_KEY: "episode_index of the frame in the raw dataset it was taken from",
    SOURCE_FRAME_KEY: "frame_index of the frame in the raw dataset it was taken from",
    SOURCE_FLIPPED_KEY: "true for a horizontally mirrored copy (image columns reversed, signed values negated)",
    DAGGER_ROUND_KEY: "caril-dagger round that added the frame (0: the original demonstrations)",
    DAGGER_SCORE_KEY: "the round's uncertainty score at the frame (NaN for strategies without one)",
    DAGGER_EXPERT_KEY: "true where the expert was driving (demonstrations, take-overs), false where the policy was",
}

# Columns whose sign flips when the image is mirrored left-right, and which of their components.
# Pose and progress describe the source (unmirrored) world and are kept as they are.
MIRRORED_COMPONENTS: dict[str, tuple[int, ...]] = {
    ACTION_KEY: (0,),
    EXECUTED_ACTION_KEY: (0,),
    LANE_KEY: (0, 1),
    EXPERT_STEERING_KEY: (0,),
}

_TASK_PREFIX = "Drive along the lane"
_TASK_RE = re.compile(r"^Drive along the lane \| town=(?P<town>[A-Za-z0-9_\-]+) \| route=(?P<route>[A-Za-z0-9_\-]+)$")


def image_key(camera: str) -> str:
    return IMAGE_KEY_PREFIX + camera


def build_task(town: str, route: str) -> str:
    """The task string of an episode recorded in ``town`` on ``route``."""
    for name, value in (("town", town), ("route", route)):
        if not re.fullmatch(r"[A-Za-z0-9_\-]+", value):
            raise ValueError(f"{name} {value!r} may only contain letters, digits, '_' and '-'")
    return f"{_TASK_PREFIX} | town={town} | route={route}"


def parse_task(task: str) -> tuple[str, str]:
    """``(town, route)`` of a task string made by :func:`build_task`."""
    match = _TASK_RE.match(task)
    if match is None:
        raise ValueError(f"not a CARIL task string: {task!r}")
    return match["town"], match["route"]


def raw_features(image_size: tuple[int, int], camera: str, storage: str = "png") -> dict[str, dict]:
    """LeRobot feature spec of a raw CARIL dataset; ``storage`` (:data:`STORAGES`) is the camera's."""
    if storage not in STORAGES:
        raise ValueError(f"unknown storage {storage!r}; choose one of {list(STORAGES)}")
    height, width = image_size
    return {
        image_key(camera): {
            "dtype": STORAGES[storage],
            "shape": (height, width, 3),
            "names": ["height", "width", "channels"],
        },
        ACTION_KEY: {"dtype": "float32", "shape": (1,), "names": ["steering"]},
        EXECUTED_ACTION_KEY: {"dtype": "float32", "shape": (1,), "names": ["steering"]},
        POSE_KEY: {"dtype": "float32", "shape": (3,), "names": ["x", "y", "heading"]},
        LANE_KEY: {"dtype": "float32", "shape": (2,), "names": ["lateral_offset", "heading_error"]},
        PROGRESS_KEY: {"dtype": "float32", "shape": (2,), "names": ["progress", "progress_fraction"]},
        EXPERT_STEERING_KEY: {"dtype": "float32", "shape": (1,), "names": ["expert_steering_rad"]},
    }


def raw_frame(
    camera: str,
    image: np.ndarray,
    task: str,
    *,
    action: ArrayLike,
    executed_action: ArrayLike,
    pose: ArrayLike,
    lane: ArrayLike,
    progress: ArrayLike,
    expert_steering: ArrayLike,
) -> dict[str, Any]:
    """One frame of the :func:`raw_features` schema for ``LeRobotDataset.add_frame``: float32 vectors."""
    values = {
        ACTION_KEY: action,
        EXECUTED_ACTION_KEY: executed_action,
        POSE_KEY: pose,
        LANE_KEY: lane,
        PROGRESS_KEY: progress,
        EXPERT_STEERING_KEY: expert_steering,
    }
    return {
        image_key(camera): image,
        **{key: np.asarray(value, dtype=np.float32).reshape(-1) for key, value in values.items()},
        "task": task,
    }


def provenance_features() -> dict[str, dict]:
    """Columns ``caril-prepare`` adds to each frame."""
    return {
        SOURCE_EPISODE_KEY: {"dtype": "int64", "shape": (1,), "names": None},
        SOURCE_FRAME_KEY: {"dtype": "int64", "shape": (1,), "names": None},
        SOURCE_FLIPPED_KEY: {"dtype": "bool", "shape": (1,), "names": None},
    }


def dagger_features() -> dict[str, dict]:
    """The provenance columns ``caril-dagger`` adds to a training dataset."""
    return {
        DAGGER_ROUND_KEY: {"dtype": "int64", "shape": (1,), "names": None},
        DAGGER_SCORE_KEY: {"dtype": "float32", "shape": (1,), "names": None},
        DAGGER_EXPERT_KEY: {"dtype": "bool", "shape": (1,), "names": None},
    }


def camera_keys(features: dict[str, dict]) -> list[str]:
    return [key for key, ft in features.items() if ft["dtype"] in ("image", "video")]


def uses_video(features: dict[str, dict]) -> bool:
    """Whether a feature spec stores a camera as video (``LeRobotDataset.create(use_videos=...)``)."""
    return any(ft["dtype"] == "video" for ft in features.values())


# ----------------------------------------------------------------------------------------------
# label statistics


def class_histogram(action: np.ndarray, scale: float, num_bins: int = DEFAULT_NUM_BINS) -> list[int]:
    """Counts per steering class of action-unit labels (bins and scale from ``caril_policy.steering``)."""
    import torch

    from caril_policy.steering import bin_edges, steering_labels

    if len(action) == 0:
        return [0] * num_bins
    labels = steering_labels(torch.from_numpy(np.asarray(action, dtype=np.float32)), scale, bin_edges(num_bins))
    return torch.bincount(labels.flatten(), minlength=num_bins).tolist()


def label_summary(action: np.ndarray, scale: float, num_bins: int = DEFAULT_NUM_BINS) -> dict[str, Any]:
    """Histogram, saturated shares and quantiles of action-unit labels, for ``meta/caril.json``."""
    import torch

    from caril_policy.steering import bin_edges, saturated_share

    action = np.asarray(action, dtype=np.float32).reshape(-1)
    tensor = torch.from_numpy(action)
    summary: dict[str, Any] = {
        "num_bins": num_bins,
        "bin_edges": [round(float(e), 6) for e in bin_edges(num_bins)],
        "class_histogram": class_histogram(action, scale, num_bins),
    }
    if len(action) == 0:
        summary.update(saturated_share={}, label_quantiles={})
        return summary
    summary["saturated_share"] = {
        "chosen_scale": saturated_share(tensor, scale),
        "paper_scale_4": saturated_share(tensor, PAPER_SCALE),
        "scale_1": saturated_share(tensor, 1.0),
    }
    absolute = np.abs(action)
    summary["label_quantiles"] = {
        **{f"q{round(q * 100):02d}": float(np.quantile(action, q)) for q in QUANTILES},
        **{f"abs_q{round(q * 100):02d}": float(np.quantile(absolute, q)) for q in (0.5, 0.9, 0.99)},
        "abs_max": float(absolute.max()),
        "mean": float(action.mean()),
        "std": float(action.std()),
    }
    return summary
