"""CarilPolicy: the LeRobot-facing policy around :class:`CarilNet`, the dual-head steering network.

``select_action`` returns (B, 1) steering in the dataset's action units, corrected by Algorithm 1 when
``config.correction_enabled``. After each call, ``policy.last_step`` (a :class:`CarilStep`) holds that
step's raw regression, class probabilities and the :class:`~caril_policy.correction.CorrectionResult`
(confidence, entropy, case, bins, corrected value), so evaluation loops and live displays read the very
numbers the action was decided with.
"""

import contextvars
import logging
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from huggingface_hub.constants import SAFETENSORS_SINGLE_FILE
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from safetensors import safe_open
from torch import Tensor, nn

from caril_policy.backbones import build_encoder
from caril_policy.caril_metadata import caril_metadata_path, read_caril_metadata
from caril_policy.cli_support import BrokenFileError
from caril_policy.configuration_caril import CarilConfig
from caril_policy.correction import CorrectionResult, correct_steering
from caril_policy.processor_caril import check_image
from caril_policy.steering import (
    bin_edges,
    steering_scale_from_quantiles,
    steering_to_bin,
    to_action_units,
    to_model_units,
)

# Set while a checkpoint is being loaded: its weights replace the backbone's, so none are fetched.
_LOADING_CHECKPOINT = contextvars.ContextVar("caril_loading_checkpoint", default=False)


def _mlp(in_features: int, dims: list[int], dropout: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for dim in dims:
        layers += [nn.Linear(in_features, dim), nn.ReLU(), nn.Dropout(dropout)]
        in_features = dim
    return nn.Sequential(*layers)


class CarilNet(nn.Module):
    """Image -> (regression (B,), class logits (B, N)): encoder, shared FC layers, two heads."""

    def __init__(self, config: CarilConfig, load_backbone_weights: bool = True):
        super().__init__()
        image_shape = tuple(config.image_features[config.image_feature_key].shape)
        weights = config.pretrained_backbone_weights if load_backbone_weights else None
        self.encoder = build_encoder(config.backbone, image_shape, weights, config.frozen_backbone_units)
        self.trunk = _mlp(self.encoder.out_features, config.fc_dims, config.dropout)
        self.regression_head = nn.Sequential(
            _mlp(config.fc_dims[-1], [config.head_dim], config.dropout), nn.Linear(config.head_dim, 1)
        )
        self.classification_head = nn.Sequential(
            _mlp(config.fc_dims[-1], [config.head_dim], config.dropout),
            nn.Linear(config.head_dim, config.num_bins),
        )

    def forward(self, images: Tensor) -> tuple[Tensor, Tensor]:
        features = self.trunk(self.encoder(images))
        return self.regression_head(features).squeeze(-1), self.classification_head(features)


@dataclass(frozen=True)
class CarilStep:
    """One ``select_action`` call: model-unit regression (B,), probabilities (B, N), the correction and
    the returned action (B, 1) in action units."""

    regression: Tensor
    probs: Tensor
    correction: CorrectionResult
    action: Tensor


class CarilPolicy(PreTrainedPolicy):
    """Confidence-aware dual-head steering policy (CARIL)."""

    config_class = CarilConfig
    name = "caril"

    def __init__(self, config: CarilConfig, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        _fill_steering_units(config, dataset_meta)
        self.config = config
        self.image_key = config.image_feature_key
        self.model = CarilNet(config, load_backbone_weights=not _LOADING_CHECKPOINT.get())
        self.register_buffer("bin_edges", bin_edges(config.num_bins), persistent=False)
        self.last_step: CarilStep | None = None
        self.reset()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config: CarilConfig | None = None, **kwargs) -> "CarilPolicy":
        """LeRobot's loader; the config comes from :meth:`CarilConfig.from_pretrained`, which names a missing
        path and another policy's checkpoint; a damaged local ``model.safetensors`` is a
        :class:`~caril_policy.cli_support.BrokenFileError` naming it (:func:`check_checkpoint_weights`)."""
        if config is None:
            config = CarilConfig.from_pretrained(pretrained_name_or_path, **kwargs)
        check_checkpoint_weights(pretrained_name_or_path)
        token = _LOADING_CHECKPOINT.set(True)
        try:
            return super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)
        finally:
            _LOADING_CHECKPOINT.reset(token)

    def get_optim_params(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def reset(self) -> None:
        """Re-seed the correction's generator (when ``correction_seed`` is set) for a new episode."""
        self._generator: torch.Generator | None = None

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """Weighted MSE + cross-entropy loss; logs the MSE, the cross-entropy and the class accuracy."""
        regression, logits = self.model(batch[self.image_key])
        # LeRobotDataset yields a (1,)-shaped feature as a scalar, so the batch is (B,) or (B, 1).
        target = to_model_units(batch[ACTION].reshape(-1), self.config.steering_scale)
        labels = steering_to_bin(target, self.bin_edges)
        mse = F.mse_loss(regression, target, reduction="none")
        cross_entropy = F.cross_entropy(logits, labels, reduction="none")
        loss = self.config.regression_loss_weight * mse + self.config.classification_loss_weight * cross_entropy
        info = {
            "mse": mse.mean().item(),
            "cross_entropy": cross_entropy.mean().item(),
            "accuracy": (logits.argmax(dim=1) == labels).float().mean().item(),
        }
        return (loss if reduction == "none" else loss.mean()), info

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """A chunk of one action, (B, 1, 1)."""
        return self.select_action(batch).unsqueeze(1)

    @torch.no_grad()
    def select_action(
        self,
        batch: dict[str, Tensor],
        *,
        correction: bool | None = None,
        mode: str | None = None,
        generators: list[torch.Generator] | None = None,
        temperature: float | None = None,
        **kwargs,
    ) -> Tensor:
        """Steering (B, 1) in action units; the step's diagnostics go to ``self.last_step``.

        ``correction``, ``mode`` and ``temperature`` override ``config.correction_enabled`` /
        ``_mode`` / ``_temperature`` for this call (an evaluator's arm chooses how the policy acts
        without touching its config);
        ``generators`` (one per batch row) replace the policy's own correction generator, so each row
        draws from a stream of its own. The steering is bounded to what the policy was trained on (model units
        [-1, 1], i.e. +-1/steering_scale action units). Raises ``ValueError`` naming the image feature for images
        of another shape than the config's, holding NaN / inf, or of another dtype than float or uint8 (uint8 is
        taken as 0-255); the pipeline's :class:`~caril_policy.processor_caril.ImageCheckStep` also refuses float
        images outside [0, 1] before it normalises them.
        """
        if self.training:  # dropout off; eval() walks every module, so only call it when needed
            self.eval()
        images = check_image(batch[self.image_key], self.image_key, self.config.image_features[self.image_key].shape)
        regression, logits = self.model(images)
        probs = (logits / (self.config.correction_temperature if temperature is None else temperature)).softmax(dim=1)
        result = correct_steering(
            regression,
            probs,
            self.bin_edges,
            tau=self.config.correction_tau,
            low_confidence=self.config.correction_low_confidence,
            entropy_threshold=self.config.correction_entropy_threshold,
            n_samples=self.config.correction_samples,
            mode=self.config.correction_mode if mode is None else mode,
            generator=self._correction_generator(regression.device) if generators is None else generators,
        )
        enabled = self.config.correction_enabled if correction is None else correction
        steering = (result.steering if enabled else regression).clamp(-1.0, 1.0)  # the labels' range, model units
        action = to_action_units(steering, self.config.steering_scale).unsqueeze(1)
        self.last_step = CarilStep(regression, probs, result, action)
        return action

    def _correction_generator(self, device: torch.device) -> torch.Generator | None:
        if self.config.correction_seed is None:
            return None
        if self._generator is None or self._generator.device != device:
            self._generator = torch.Generator(device=device).manual_seed(self.config.correction_seed)
        return self._generator


def check_checkpoint_weights(pretrained_name_or_path) -> None:
    """Refuse a local checkpoint whose ``model.safetensors`` cannot be read (truncated, not safetensors) with a
    :class:`~caril_policy.cli_support.BrokenFileError` naming the file; reads its header only. A Hub repo id or a
    directory without the file is left to LeRobot's loader."""
    path = Path(pretrained_name_or_path).expanduser() / SAFETENSORS_SINGLE_FILE
    if not path.is_file():
        return
    try:
        with safe_open(path, framework="pt"):  # checks the header against the file's size
            pass
    except Exception as error:  # safetensors raises its own type, OSError, ...
        raise BrokenFileError(
            f"{path} is damaged ({error}); the checkpoint cannot be loaded: copy it again or use another checkpoint"
        ) from None


def _fill_steering_units(config: CarilConfig, dataset_meta) -> None:
    """Take ``steering_scale`` / ``steering_range_rad`` (and ``world``) from the dataset when unset.

    A CARIL dataset records both in ``meta/caril.json``. Any other LeRobotDataset gets the scale from
    its action statistics (``q01`` / ``q99`` in ``meta/stats.json``: about 1% of the labels clip at
    each end, see :func:`~caril_policy.steering.steering_scale_from_quantiles`) and no steering range.
    ``world`` (the driving world the data were recorded in) comes from ``meta/caril.json`` only. The values
    end up in the config, hence in every checkpoint's ``config.json``.
    """
    recorded = {}
    if dataset_meta is not None and caril_metadata_path(dataset_meta.root).is_file():
        recorded = read_caril_metadata(dataset_meta.root)
    elif dataset_meta is not None and config.steering_scale is None:
        recorded = {"steering_scale": _scale_from_action_stats(dataset_meta)}
    if config.world is None and recorded.get("world") is not None:
        config.world = dict(recorded["world"])
    for key in ("steering_scale", "steering_range_rad"):
        value = recorded.get(key)
        if getattr(config, key) is None:
            setattr(config, key, value)
        elif value is not None and value != getattr(config, key):
            logging.warning("policy %s=%s differs from the dataset's recorded %s", key, getattr(config, key), value)
    if config.steering_scale is None:
        where = f"the dataset at {dataset_meta.root}" if dataset_meta is not None else "no dataset was given and it"
        raise ValueError(
            f"steering_scale is not set and {where} records none in meta/caril.json (written by caril-collect "
            "and caril-prepare) nor action quantiles in meta/stats.json; pass --policy.steering_scale=<value> "
            "(paper: 4)"
        )


def _scale_from_action_stats(dataset_meta) -> float | None:
    """``steering_scale_from_quantiles`` of the dataset's action ``q01`` / ``q99``, logged; None without them."""
    stats = (dataset_meta.stats or {}).get(ACTION) or {}
    if "q01" not in stats or "q99" not in stats:
        return None
    low, high = (float(torch.as_tensor(stats[q]).reshape(-1)[0]) for q in ("q01", "q99"))
    scale = steering_scale_from_quantiles(low, high)
    logging.info(
        "steering_scale=%g from the action statistics of %s (q01 %.4g, q99 %.4g; about 1%% of the labels clip "
        "at each end): it has no meta/caril.json; pass --policy.steering_scale to choose another",
        scale,
        dataset_meta.root,
        low,
        high,
    )
    return scale
