"""Can the CARIL policy train on this dataset? Answered from the dataset's metadata, before any work.

:func:`check_training_dataset` is the one place that says what CARIL needs of a dataset (its
``meta/info.json`` features) for a given :class:`~caril_policy.configuration_caril.CarilConfig`: a camera
to drive from (``--policy.image_key`` when there are several), an RGB image the backbone can encode, an
action it can steer with, backbone weights that exist and fit the backbone. ``CarilPolicy`` fails on the
same things when it is built; this check says so before ``lerobot-train`` loads the dataset, builds the
frame cache or the policy (:func:`caril_policy.lerobot_patches.install_lerobot_train_dataset_check`).

:func:`lerobot_train_dataset_problem` adds what ``lerobot-train`` needs of the dataset's files: a local
copy LeRobot can load (complete and undamaged), or a Hub it can download from.
"""

from __future__ import annotations

from pathlib import Path

from caril_policy.backbones import check_encoder
from caril_policy.configuration_caril import CarilConfig
from caril_policy.data.lerobot_io import dataset_problem


def check_training_dataset(config: CarilConfig, features: dict[str, dict]) -> None:
    """Raise a ``ValueError`` (or ``FileNotFoundError`` / ``RuntimeError`` for the backbone weights) naming what
    ``config``'s policy cannot use in a dataset with these LeRobot ``features`` (``meta/info.json``'s)."""
    probe = config.check_dataset(features)
    image_shape = tuple(probe.image_features[probe.image_feature_key].shape)
    # A policy loaded from a checkpoint (--policy.path, --resume) takes its weights from there, never these.
    weights = None if probe.pretrained_path is not None else probe.pretrained_backbone_weights
    check_encoder(probe.backbone, image_shape, weights)


def lerobot_train_dataset_problem(dataset, config: CarilConfig) -> str | None:
    """Why ``lerobot-train`` cannot train ``config``'s CARIL policy on ``dataset`` (its ``DatasetConfig``), in
    one sentence naming the flag or file and what to do; ``None`` when it can, or when only a download from
    the Hub can tell (the dataset is checked again, from its metadata, once LeRobot has it)."""
    import huggingface_hub.constants
    from lerobot.utils.constants import HF_LEROBOT_HOME

    offline = huggingface_hub.constants.HF_HUB_OFFLINE
    if isinstance(dataset.repo_id, list) or getattr(dataset, "streaming", False):
        return None  # several datasets or streaming: LeRobot's own loaders tell
    explicit = dataset.root is not None
    root = Path(dataset.root) if explicit else HF_LEROBOT_HOME / dataset.repo_id
    flag = f"--dataset.root={dataset.root}" if explicit else f"--dataset.repo_id={dataset.repo_id}"
    if not (root / "meta" / "info.json").is_file():
        if not offline:
            return None  # LeRobot downloads it
        return (
            f"{flag}: no local dataset at {root} and the Hub is offline (HF_HUB_OFFLINE=1), so LeRobot cannot "
            "download it; unset HF_HUB_OFFLINE to download it, or pass --dataset.root=<a local LeRobot dataset>"
        )
    damaged = dataset_problem(root, missing_ok=True)
    if damaged is not None:
        return f"{flag}: {damaged}"
    incomplete = dataset_problem(root)
    if incomplete is not None:
        if not offline:
            return None  # LeRobot downloads the missing files
        return (
            f"{flag}: {incomplete}, and the Hub is offline (HF_HUB_OFFLINE=1) so LeRobot cannot download them; "
            "copy the dataset there again, or unset HF_HUB_OFFLINE"
        )
    return training_features_problem(flag, root, config)


def training_features_problem(flag: str, root: Path, config: CarilConfig) -> str | None:
    """:func:`check_training_dataset` on the dataset at ``root`` as one sentence starting with ``flag``."""
    import json

    features = json.loads((root / "meta" / "info.json").read_text())["features"]
    try:
        check_training_dataset(config, features)
    except (ValueError, FileNotFoundError, RuntimeError) as error:
        return f"{flag}: the CARIL policy cannot train on this dataset: {error}"
    return None
