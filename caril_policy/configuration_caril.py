"""CarilConfig: the LeRobot configuration of the CARIL dual-head steering policy (registered as "caril")."""

import copy
import json
import math
from dataclasses import dataclass, field, fields
from pathlib import Path

from huggingface_hub.utils import HFValidationError, validate_repo_id
from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES
from lerobot.utils.feature_utils import dataset_to_policy_features

from caril_policy.backbones import BACKBONES, IMAGENET, PAPER_FROZEN_UNITS, check_weights
from caril_policy.cli_support import BrokenFileError, ConfigError
from caril_policy.correction import CORRECTION_MODES, CORRECTION_RULES, CorrectionRule
from caril_policy.scheduler import ExponentialDecaySchedulerConfig

FRONT_CAMERA = f"{OBS_IMAGES}.front"  # the camera chosen among several when image_key is unset


@PreTrainedConfig.register_subclass("caril")
@dataclass
class CarilConfig(PreTrainedConfig):
    """Configuration of :class:`~caril_policy.modeling_caril.CarilPolicy`; paper values in brackets.

    Inputs and outputs:
        image_key: The camera feature to drive from. ``None`` uses the one image feature the dataset
            declares (any name, e.g. ``observation.images.front`` or ``observation.image``), or of several
            cameras the front one (``observation.images.front``, as LeRobot's EarthRover robot records it);
            set it to choose another. Other cameras are ignored.
        use_state: Feed ``observation.state`` (normalised, MEAN_STD) to the heads beside the image features
            [False: the paper drives from the image alone and ignores any state].
        steering_action: The name of the steering dimension of a multi-dimensional action (matched against
            the dataset's ``action`` feature ``names``, e.g. ``"angular_velocity"`` for LeRobot's EarthRover
            robot): that dimension is classified and corrected; the others are regressed plainly by a head
            of their own (MSE, weighted by ``regression_loss_weight``, in action units). ``None``: the action
            must be one steering value. Steering is in action units (see :mod:`caril_policy.steering`).
        action_feature_names: The names of the action's dimensions; LeRobot's ``make_policy`` fills it from the
            dataset (and ``lerobot-rollout`` orders the robot's action by it).

    Encoder and heads:
        backbone: ``"resnet50"`` [paper], ``"resnet18"`` or ``"pilotnet"`` (small CNN for CPU training).
        pretrained_backbone_weights: ``"imagenet"`` [paper] for the backbone's torchvision ImageNet
            weights, a torchvision weights name (``"ResNet50_Weights.IMAGENET1K_V2"``), a local weights file
            (the ``.pth`` torchvision downloads, or ``.safetensors``), or ``None`` to start from scratch.
            Only used when a policy is created; loading a checkpoint never fetches them.
        frozen_backbone_units: Leading backbone units kept frozen (ResNets: the stem, then each residual
            block). ``None``: 11 for a pretrained resnet50 [paper: Keras' first 120 layers], else 0.
        fc_dims: The shared fully connected layers after the encoder [256, 128].
        head_dim: The hidden layer of each head [64].
        dropout: Dropout after every hidden fully connected layer [0.3].
        num_bins: Classification bins over [-1, 1] in model units [11].

    Steering units (read from the training dataset's ``meta/caril.json`` when ``None``):
        steering_scale: Action units -> model units factor before clipping to [-1, 1] [4].
        steering_range_rad: The env's steering angle for action +-1; recorded so evaluators can rebuild
            the driving world the data came from. Not used by the network.
        world: The driving world the training data were recorded in (the dataset's ``meta/caril.json``
            ``"world"``, a :class:`~caril_policy.sim.world.World` as a dict), so that the checkpoint
            carries it to ``caril-eval`` and ``lerobot-eval --env.type=caril_driving`` (which refuse another
            steering range, image size or camera; see :meth:`trained_world`). Not used by the network.

    Loss: ``regression_loss_weight * MSE + classification_loss_weight * cross-entropy`` [0.5, 0.5].

    Correction (Algorithm 1, see :mod:`caril_policy.correction`):
        correction_enabled: Apply the correction in ``select_action`` [True]. The diagnostics are
            computed either way.
        correction_tau [0.9], correction_low_confidence [0.5], correction_entropy_threshold [1.5],
        correction_samples [10], correction_mode: ``"sampled"`` [paper code] or ``"expected"``.
        correction_seed: Seed of the correction's random generator, re-seeded at every ``reset()``;
            ``None`` uses torch's global generator.
        correction_temperature: The classifier's probabilities are ``softmax(logits / T)`` [1.0, the paper];
            ``caril-calibrate`` fits T on a validation set (temperature scaling) and writes it here.
        correction_rule: How the heads are joined (:data:`~caril_policy.correction.CORRECTION_RULES`):
            ``"algorithm1"`` [the paper: the four cases above], ``"disagreement"`` (the class expectation where
            ``|regression - class centre| > correction_disagreement_threshold``), ``"blend"`` (weighted by max p)
            or ``"learned_gate"`` (a logistic gate with ``correction_gate``). ``caril-calibrate --rule`` fits the
            threshold or the gate on validation frames and writes rule and parameters here.
        correction_disagreement_threshold: The disagreement rule's threshold, model units [None: needed by it].
        correction_gate: The learned gate's intercept and coefficients of (max p, entropy, disagreement)
            [None: needed by it].

    Optimizer preset (used by lerobot-train unless ``--use_policy_training_preset=false``): Adam with
    ``lr = optimizer_lr * optimizer_lr_decay_rate ** (step / optimizer_lr_decay_steps)``
    [1e-5, 0.96, 10,000]; ``optimizer_weight_decay`` [0; the reference code's L2 0.01 on dense layers is
    not in the paper].
    """

    n_obs_steps: int = 1
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )

    image_key: str | None = None
    use_state: bool = False
    steering_action: str | None = None
    action_feature_names: list[str] | None = None

    backbone: str = "resnet50"
    pretrained_backbone_weights: str | None = IMAGENET
    frozen_backbone_units: int | None = None
    fc_dims: list[int] = field(default_factory=lambda: [256, 128])
    head_dim: int = 64
    dropout: float = 0.3
    num_bins: int = 11

    steering_scale: float | None = None
    steering_range_rad: float | None = None
    world: dict | None = None

    regression_loss_weight: float = 0.5
    classification_loss_weight: float = 0.5

    correction_enabled: bool = True
    correction_tau: float = 0.9
    correction_low_confidence: float = 0.5
    correction_entropy_threshold: float = 1.5
    correction_samples: int = 10
    correction_mode: str = "sampled"
    correction_seed: int | None = 0
    correction_temperature: float = 1.0
    correction_rule: str = "algorithm1"
    correction_disagreement_threshold: float | None = None
    correction_gate: list[float] | None = None

    optimizer_lr: float = 1e-5
    optimizer_lr_decay_rate: float = 0.96
    optimizer_lr_decay_steps: int = 10_000
    optimizer_weight_decay: float = 0.0

    def __post_init__(self) -> None:
        """Validate every field (each float field finite first: NaN passes every range comparison); a
        :class:`~caril_policy.cli_support.ConfigError` names the ``--policy.*`` flag."""
        super().__post_init__()
        for name in _float_fields(self):
            _check_finite(self, name)
        if self.backbone not in BACKBONES:
            raise _bad("backbone", f"is {self.backbone!r}; choose one of {', '.join(BACKBONES)}")
        try:
            check_weights(self.backbone, self.pretrained_backbone_weights)
        except ValueError as error:
            raise ConfigError(f"--policy.pretrained_backbone_weights: {error}") from None
        if self.frozen_backbone_units is None:
            pretrained = self.pretrained_backbone_weights is not None
            self.frozen_backbone_units = PAPER_FROZEN_UNITS.get(self.backbone, 0) if pretrained else 0
        elif self.frozen_backbone_units < 0:
            raise _bad("frozen_backbone_units", f"must be >= 0, got {self.frozen_backbone_units}")
        elif self.frozen_backbone_units > 0 and self.pretrained_backbone_weights is None:
            raise _bad(
                "frozen_backbone_units",
                f"is {self.frozen_backbone_units} without --policy.pretrained_backbone_weights: that freezes "
                "random features; set it to 0 or give pretrained weights",
            )
        if self.num_bins < 2:
            raise _bad("num_bins", f"must be at least 2, got {self.num_bins}")
        for name in ("correction_tau", "correction_low_confidence"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise _bad(name, f"must be in (0, 1], got {getattr(self, name)}")
        if self.correction_mode not in CORRECTION_MODES:
            raise _bad("correction_mode", f"is {self.correction_mode!r}; choose one of {', '.join(CORRECTION_MODES)}")
        if self.correction_rule not in CORRECTION_RULES:
            raise _bad("correction_rule", f"is {self.correction_rule!r}; choose one of {', '.join(CORRECTION_RULES)}")
        try:
            self.rule()
        except ValueError as error:
            flag = "correction_gate" if self.correction_rule == "learned_gate" else "correction_disagreement_threshold"
            raise _bad(flag, f"is unusable with --policy.correction_rule={self.correction_rule}: {error}") from None
        if not 0.0 < self.correction_temperature < float("inf"):
            raise _bad("correction_temperature", f"must be a positive number, got {self.correction_temperature}")
        if self.correction_samples < 1:
            raise _bad("correction_samples", f"must be at least 1, got {self.correction_samples}")
        if not (self.fc_dims and all(d > 0 for d in self.fc_dims)):
            raise _bad("fc_dims", f"must be a non-empty list of positive sizes, got {self.fc_dims}")
        if self.head_dim <= 0:
            raise _bad("head_dim", f"must be positive, got {self.head_dim}")
        if not 0.0 <= self.dropout < 1.0:
            raise _bad("dropout", f"must be in [0, 1), got {self.dropout}")
        for name in ("regression_loss_weight", "classification_loss_weight"):
            if getattr(self, name) < 0:
                raise _bad(name, f"must be >= 0, got {getattr(self, name)}")
        for name in ("steering_scale", "steering_range_rad", "optimizer_lr"):
            if getattr(self, name) is not None and getattr(self, name) <= 0:
                raise _bad(name, f"must be positive, got {getattr(self, name)}")
        for name in ("correction_entropy_threshold", "optimizer_weight_decay"):
            if getattr(self, name) < 0:
                raise _bad(name, f"must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.optimizer_lr_decay_rate <= 1.0:
            raise _bad("optimizer_lr_decay_rate", f"must be in (0, 1], got {self.optimizer_lr_decay_rate}")
        if self.optimizer_lr_decay_steps < 1:
            raise _bad("optimizer_lr_decay_steps", f"must be at least 1, got {self.optimizer_lr_decay_steps}")
        if self.normalization_mapping.get("ACTION") is not NormalizationMode.IDENTITY:
            raise ConfigError(
                "--policy.normalization_mapping['ACTION'] must be IDENTITY: steering_scale maps action units to "
                "model units"
            )

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, **kwargs) -> "CarilConfig":
        """LeRobot's loader, with a clear error for a missing local path and for another policy's checkpoint."""
        name = str(pretrained_name_or_path)
        if not Path(name).expanduser().exists() and not _is_repo_id(name):
            raise FileNotFoundError(
                f"checkpoint {name} does not exist (nor is it a Hub repo id user/name): pass a pretrained_model "
                "directory, e.g. <output_dir>/checkpoints/last/pretrained_model"
            )
        try:
            config = super().from_pretrained(pretrained_name_or_path, **kwargs)
        except json.JSONDecodeError as error:
            raise BrokenFileError(
                f"{name}: config.json is not valid JSON ({error}); the checkpoint is damaged, copy or save it again"
            ) from None
        if not isinstance(config, cls):
            raise ValueError(
                f"{name} is a checkpoint of the {config.type!r} policy, not of 'caril': load it with that policy's "
                "class, or with LeRobot's make_policy"
            )
        return config

    def rule(self) -> CorrectionRule:
        """The correction rule ``select_action`` applies, with its parameters."""
        gate = None if self.correction_gate is None else tuple(float(value) for value in self.correction_gate)
        if gate is not None and not all(math.isfinite(value) for value in gate):
            raise ValueError(f"the gate's values must be finite numbers, got {list(gate)}")
        return CorrectionRule(self.correction_rule, self.correction_disagreement_threshold, gate)

    @property
    def image_feature_key(self) -> str:
        """The input feature the policy drives from (see ``image_key``)."""
        images = list(self.image_features)
        if self.image_key is not None:
            if self.image_key not in images:
                raise ValueError(f"image_key {self.image_key!r} is not an image feature; image features: {images}")
            return self.image_key
        if not images:
            raise ValueError(
                f"CARIL drives from one camera image but no image feature was given "
                f"(input features: {list(self.input_features or {})})"
            )
        if len(images) > 1:
            if FRONT_CAMERA in images:
                return FRONT_CAMERA
            raise ValueError(
                f"several image features {images} and none is {FRONT_CAMERA}: choose the camera to drive from "
                "with --policy.image_key=<one of them>"
            )
        return images[0]

    @property
    def action_dim(self) -> int:
        """The number of action dimensions (1: steering alone)."""
        return int(self.output_features[ACTION].shape[0])

    @property
    def steering_index(self) -> int:
        """The position of the steering in the action (0 for a 1-D action; see ``steering_action``)."""
        if self.steering_action is None:
            return 0
        return list(self.action_feature_names).index(self.steering_action)

    def trained_world(self, fallback=None):
        """The :class:`~caril_policy.sim.world.World` the policy was trained in, or ``None`` when the
        checkpoint records none (``world`` unset: trained before worlds travelled with checkpoints, or not
        on caril-collect data) and no ``fallback`` world is given.

        It is the recorded ``world`` (else ``fallback``) with what the policy itself was trained on: the
        camera of the ``observation.images.<camera>`` feature it drives from, that feature's image size and
        ``steering_range_rad`` (when set); no step limit but the route's own.
        """
        from caril_policy.sim.world import World

        if self.world is None and fallback is None:
            return None
        recorded = World.from_dict(self.world) if self.world is not None else fallback
        key = self.image_feature_key
        changes = {"image_size": tuple(self.image_features[key].shape[1:]), "max_steps": None}
        if key.startswith(f"{OBS_IMAGES}."):
            changes["camera"] = key.removeprefix(f"{OBS_IMAGES}.")
        if self.steering_range_rad is not None:
            changes["steering_range"] = self.steering_range_rad
        return recorded.replace(**changes)

    def validate_features(self) -> None:
        """Check the dataset's features against the config: one (3, H, W) camera to drive from, an action whose
        steering dimension is known (see ``steering_action``) and ``observation.state`` when ``use_state``.
        Raises ``ValueError`` naming the flag that chooses."""
        image_shape = self.image_features[self.image_feature_key].shape
        if len(image_shape) != 3 or image_shape[0] != 3:
            raise ValueError(f"expected a (3, H, W) RGB image feature, got shape {tuple(image_shape)}")
        action = (self.output_features or {}).get(ACTION)
        shape = None if action is None else tuple(action.shape)
        if action is None or action.type is not FeatureType.ACTION or len(shape) != 1 or shape[0] < 1:
            raise ValueError(f"CARIL needs a 1-dimensional action vector holding the steering, got shape {shape}")
        names = self.action_feature_names
        if names is not None and len(names) != shape[0]:
            raise ValueError(f"action_feature_names {names} do not match the action's shape {shape}")
        if self.steering_action is None and shape != (1,):
            raise ValueError(
                f"CARIL predicts one steering value: the action must be 1-dimensional steering, got shape {shape} "
                f"(names {names}); or name its steering dimension with --policy.steering_action=<name>"
            )
        if self.steering_action is not None:
            if names is None:
                raise ValueError(
                    f"--policy.steering_action={self.steering_action}: the dataset's action feature names no "
                    "dimensions (its 'names' in meta/info.json), so the steering cannot be found"
                )
            if self.steering_action not in names:
                raise ValueError(
                    f"--policy.steering_action={self.steering_action} is not a dimension of the action; its "
                    f"dimensions: {', '.join(map(str, names))}"
                )
        if self.use_state and self.robot_state_feature is None:
            raise ValueError(
                "--policy.use_state=true but the dataset has no observation.state feature; set it to false"
            )

    def check_dataset(self, features: dict[str, dict]) -> "CarilConfig":
        """:meth:`validate_features` against a dataset's feature dict (``meta/info.json``'s ``features``, as
        ``make_policy`` would give them), before any policy is built; this config is left unchanged, the
        checked copy with those features is returned."""
        policy_features = dataset_to_policy_features(features)
        probe = copy.copy(self)
        probe.output_features = {k: ft for k, ft in policy_features.items() if ft.type is FeatureType.ACTION}
        probe.input_features = self.input_features or {
            k: ft for k, ft in policy_features.items() if k not in probe.output_features
        }
        names = (features.get(ACTION) or {}).get("names")
        if probe.action_feature_names is None and names is not None:
            probe.action_feature_names = list(names)
        probe.validate_features()
        return probe

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay)

    def get_scheduler_preset(self) -> ExponentialDecaySchedulerConfig:
        return ExponentialDecaySchedulerConfig(
            decay_rate=self.optimizer_lr_decay_rate, decay_steps=self.optimizer_lr_decay_steps
        )

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None


def _float_fields(config: CarilConfig) -> list[str]:
    """The names of the config's float fields (``float`` or ``float | None``)."""
    return [f.name for f in fields(config) if f.type in (float, float | None)]


def _check_finite(config: CarilConfig, name: str) -> None:
    """Refuse a float field that is NaN or infinite (every range check passes NaN: it compares False)."""
    value = getattr(config, name)
    if value is not None and not (isinstance(value, int | float) and math.isfinite(value)):
        raise _bad(name, f"must be a finite number, got {value}")


def _bad(field: str, problem: str) -> ConfigError:
    return ConfigError(f"--policy.{field} {problem}")


def _is_repo_id(name: str) -> bool:
    try:
        validate_repo_id(name)
    except HFValidationError:
        return False
    return True
