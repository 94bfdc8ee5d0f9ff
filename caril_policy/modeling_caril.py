"""CarilPolicy: the LeRobot-facing policy around :class:`CarilNet`, the dual-head steering network.

``select_action`` returns (B, action_dim) in the dataset's action units: the steering (the whole action, or
the ``config.steering_action`` dimension of a multi-dimensional one) corrected by ``config.correction_rule``
(Algorithm 1 by default) when ``config.correction_enabled``, the other dimensions as their own head regresses
them. After each call,
``policy.last_step`` (a :class:`CarilStep`) holds that step's raw regression, class probabilities and the
:class:`~caril_policy.correction.CorrectionResult` (confidence, entropy, case, bins, corrected value), so
evaluation loops and live displays read the very numbers the action was decided with.
"""

import contextvars
import logging
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from huggingface_hub.constants import SAFETENSORS_SINGLE_FILE
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from safetensors import safe_open
from torch import Tensor, nn

from caril_policy.backbones import build_encoder
from caril_policy.caril_metadata import check_not_a_stripped_caril_dataset, read_dataset_record
from caril_policy.cli_support import BrokenFileError
from caril_policy.configuration_caril import CarilConfig
from caril_policy.correction import CorrectionResult, CorrectionRule, correct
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
    """Image (and state) -> (regression (B,), class logits (B, N)): encoder, shared FC layers, two heads.

    With ``config.use_state`` the state vector joins the shared features before the heads; a
    multi-dimensional action gets a third head, :attr:`action_head`, regressing its other dimensions
    (:meth:`forward_all`). A 1-D action without state builds exactly the paper's network.
    """

    def __init__(self, config: CarilConfig, load_backbone_weights: bool = True):
        super().__init__()
        image_shape = tuple(config.image_features[config.image_feature_key].shape)
        weights = config.pretrained_backbone_weights if load_backbone_weights else None
        self.encoder = build_encoder(config.backbone, image_shape, weights, config.frozen_backbone_units)
        self.trunk = _mlp(self.encoder.out_features, config.fc_dims, config.dropout)
        head_in = config.fc_dims[-1] + (config.robot_state_feature.shape[0] if config.use_state else 0)
        self.regression_head = nn.Sequential(
            _mlp(head_in, [config.head_dim], config.dropout), nn.Linear(config.head_dim, 1)
        )
        self.classification_head = nn.Sequential(
            _mlp(head_in, [config.head_dim], config.dropout),
            nn.Linear(config.head_dim, config.num_bins),
        )
        self.action_head = None  # created last, so a 1-D policy's parameters are drawn as before
        if config.action_dim > 1:
            self.action_head = nn.Sequential(
                _mlp(head_in, [config.head_dim], config.dropout), nn.Linear(config.head_dim, config.action_dim - 1)
            )

    def forward(self, images: Tensor, state: Tensor | None = None) -> tuple[Tensor, Tensor]:
        regression, logits, _ = self.forward_all(images, state)
        return regression, logits

    def forward_all(self, images: Tensor, state: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor | None]:
        """Regression (B,), logits (B, N) and the other action dimensions (B, action_dim - 1) (``None`` for a
        1-D action); ``state`` (B, S) is used when the network was built with ``use_state``."""
        return self.heads(self.encoder(images), state)

    def heads(self, encoded: Tensor, state: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor | None]:
        """:meth:`forward_all` from the encoder's output (B, F)."""
        features = self.trunk(encoded)
        if state is not None:
            features = torch.cat([features, state.reshape(features.shape[0], -1).to(features.dtype)], dim=1)
        others = None if self.action_head is None else self.action_head(features)
        return self.regression_head(features).squeeze(-1), self.classification_head(features), others


@dataclass(frozen=True)
class CarilStep:
    """One ``select_action`` call: model-unit regression (B,), probabilities (B, N), the correction, the
    returned action (B, action_dim) in action units and the encoder's output (B, F) it came from."""

    regression: Tensor
    probs: Tensor
    correction: CorrectionResult
    action: Tensor
    encoded: Tensor


class CarilPolicy(PreTrainedPolicy):
    """Confidence-aware dual-head steering policy (CARIL)."""

    config_class = CarilConfig
    name = "caril"

    def __init__(self, config: CarilConfig, dataset_meta=None, dataset_stats=None, **kwargs):
        super().__init__(config)
        if config.action_feature_names is None and dataset_meta is not None:
            names = dataset_meta.features.get(ACTION, {}).get("names")
            config.action_feature_names = None if names is None else list(names)
        config.validate_features()
        _fill_steering_units(config, dataset_meta, dataset_stats)
        self.config = config
        self.image_key = config.image_feature_key
        self.state_key = OBS_STATE if config.use_state else None
        self.steering_index = config.steering_index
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
        """Weighted MSE + cross-entropy loss on the steering (plus ``regression_loss_weight`` x the MSE of the
        other action dimensions); logs the MSEs, the cross-entropy and the class accuracy."""
        regression, logits, others = self.model.forward_all(batch[self.image_key], self._state(batch))
        # LeRobotDataset yields a (1,)-shaped feature as a scalar, so a 1-D action's batch is (B,) or (B, 1).
        action = batch[ACTION]
        steering = action.reshape(-1) if others is None else action[:, self.steering_index]
        target = to_model_units(steering, self.config.steering_scale)
        labels = steering_to_bin(target, self.bin_edges)
        mse = F.mse_loss(regression, target, reduction="none")
        cross_entropy = F.cross_entropy(logits, labels, reduction="none")
        loss = self.config.regression_loss_weight * mse + self.config.classification_loss_weight * cross_entropy
        info = {
            "mse": mse.mean().item(),
            "cross_entropy": cross_entropy.mean().item(),
            "accuracy": (logits.argmax(dim=1) == labels).float().mean().item(),
        }
        if others is not None:
            other_mse = F.mse_loss(others, self._other_dims(action), reduction="none").mean(dim=1)
            loss = loss + self.config.regression_loss_weight * other_mse
            info["mse_other_actions"] = other_mse.mean().item()
        return (loss if reduction == "none" else loss.mean()), info

    def _state(self, batch: dict[str, Tensor]) -> Tensor | None:
        return None if self.state_key is None else batch[self.state_key]

    def _other_dims(self, action: Tensor) -> Tensor:
        """The columns of a (B, action_dim) action other than the steering."""
        return torch.cat([action[:, : self.steering_index], action[:, self.steering_index + 1 :]], dim=1)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """A chunk of one action, (B, 1, action_dim)."""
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
        rule: CorrectionRule | None = None,
        **kwargs,
    ) -> Tensor:
        """The action (B, action_dim) in action units, the steering corrected; the step's diagnostics go to
        ``self.last_step``.

        ``correction``, ``mode``, ``temperature`` and ``rule`` override ``config.correction_enabled`` /
        ``_mode`` / ``_temperature`` / :meth:`~caril_policy.configuration_caril.CarilConfig.rule` for this call
        (an evaluator's arm chooses how the policy acts without touching its config);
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
        encoded = self.model.encoder(images)
        regression, logits, others = self.model.heads(encoded, self._state(batch))
        probs = (logits / (self.config.correction_temperature if temperature is None else temperature)).softmax(dim=1)
        result = correct(
            regression,
            probs,
            self.bin_edges,
            self.config.rule() if rule is None else rule,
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
        if others is not None:
            i = self.steering_index
            action = torch.cat([others[:, :i], action, others[:, i:]], dim=1)
        self.last_step = CarilStep(regression, probs, result, action, encoded)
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


def _fill_steering_units(config: CarilConfig, dataset_meta, dataset_stats=None) -> None:
    """Take ``steering_scale`` / ``steering_range_rad`` (and ``world``) from the dataset when unset.

    A CARIL dataset records both (see :func:`~caril_policy.caril_metadata.read_dataset_record`: its
    ``meta/caril.json``, else the copy in ``meta/info.json`` that LeRobot's dataset tools keep). Any other
    LeRobotDataset gets the scale from its steering's action statistics (``q01`` / ``q99`` of
    ``dataset_stats``, else of ``dataset_meta.stats``: about 1% of the labels clip at each end, see
    :func:`~caril_policy.steering.steering_scale_from_quantiles`) and no steering range. ``world`` (the
    driving world the data were recorded in) comes from the record only. The values end up in the config,
    hence in every checkpoint's ``config.json``. A dataset recorded by CARIL whose record was lost is refused.
    """
    recorded = read_dataset_record(dataset_meta.root) if dataset_meta is not None else None
    if recorded is None and config.steering_scale is None:
        if dataset_meta is not None:
            check_not_a_stripped_caril_dataset(dataset_meta.root, "pass --policy.steering_scale=<value>")
        stats = dataset_stats if dataset_stats is not None else getattr(dataset_meta, "stats", None)
        where = dataset_meta.root if dataset_meta is not None else "the dataset_stats given"
        recorded = {"steering_scale": _scale_from_action_stats(stats, config.steering_index, where)}
    recorded = recorded or {}
    if config.world is None and recorded.get("world") is not None:
        config.world = dict(recorded["world"])
    for key in ("steering_scale", "steering_range_rad"):
        value = recorded.get(key)
        if getattr(config, key) is None:
            setattr(config, key, value)
        elif value is not None and value != getattr(config, key):
            logging.warning("policy %s=%s differs from the dataset's recorded %s", key, getattr(config, key), value)
    if config.steering_scale is None:
        if dataset_meta is not None:
            where = f"the dataset at {dataset_meta.root}"
        elif dataset_stats is not None:
            where = "the dataset_stats given record no action quantiles and"
        else:
            where = "no dataset was given and it"
        raise ValueError(
            f"steering_scale is not set and {where} records none in meta/caril.json (written by caril-collect "
            "and caril-prepare) nor action quantiles in meta/stats.json; pass --policy.steering_scale=<value> "
            "(paper: 4)"
        )


def _scale_from_action_stats(stats, index: int, where) -> float | None:
    """``steering_scale_from_quantiles`` of the steering's action ``q01`` / ``q99``, logged; None without them."""
    action = (stats or {}).get(ACTION) or {}
    if "q01" not in action or "q99" not in action:
        return None
    low, high = (float(torch.as_tensor(action[q]).reshape(-1)[index]) for q in ("q01", "q99"))
    scale = steering_scale_from_quantiles(low, high)
    logging.info(
        "steering_scale=%g from the action statistics of %s (q01 %.4g, q99 %.4g; about 1%% of the labels clip "
        "at each end): it has no meta/caril.json; pass --policy.steering_scale to choose another",
        scale,
        where,
        low,
        high,
    )
    return scale
