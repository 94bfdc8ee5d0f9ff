"""Image encoders for CARIL: torchvision ResNets (the paper: ResNet-50 on ImageNet) and a small PilotNet CNN.

Each encoder is a sequence of *units* that can be frozen from the front: for ResNets the stem
(conv1, bn1) followed by every residual block; for PilotNet its five convolutions. The paper froze
Keras' first 120 ResNet-50 layers, i.e. the stem, stages 2-3 and three blocks of stage 4: 11 units.
"""

from pathlib import Path
from urllib.error import URLError
from urllib.parse import urlparse

import torch
import torchvision
from safetensors import safe_open
from safetensors.torch import load_file
from torch import Tensor, nn

BACKBONES: tuple[str, ...] = ("resnet50", "resnet18", "pilotnet")
IMAGENET = "imagenet"
IMAGENET_WEIGHTS = {
    "resnet50": "ResNet50_Weights.IMAGENET1K_V1",
    "resnet18": "ResNet18_Weights.IMAGENET1K_V1",
}
PAPER_FROZEN_UNITS = {"resnet50": 11}
WEIGHT_FILE_SUFFIXES = (".pth", ".pt", ".bin", ".safetensors")


class Encoder(nn.Module):
    """Image (B, 3, H, W) -> features (B, out_features); the first ``frozen_units`` units stay frozen.

    Frozen units keep ``requires_grad=False`` and stay in eval mode (batch-norm statistics frozen too,
    as Keras does for non-trainable layers).
    """

    def __init__(self, units: list[nn.Module], head: nn.Module, out_features: int, frozen_units: int):
        super().__init__()
        if not 0 <= frozen_units <= len(units):
            raise ValueError(f"frozen_backbone_units must be in [0, {len(units)}], got {frozen_units}")
        self.units = nn.ModuleList(units)
        self.head = head
        self.out_features = out_features
        self.frozen_units = frozen_units
        for unit in self.units[:frozen_units]:
            unit.requires_grad_(False)

    def train(self, mode: bool = True) -> "Encoder":
        super().train(mode)
        for unit in self.units[: self.frozen_units]:
            unit.eval()
        return self

    def forward(self, images: Tensor) -> Tensor:
        x = images
        for unit in self.units:
            x = unit(x)
        return self.head(x)


def weights_name(backbone: str, weights: str | None) -> str | None:
    """Resolve the ``"imagenet"`` alias to the backbone's torchvision weights name."""
    if weights == IMAGENET:
        if backbone not in IMAGENET_WEIGHTS:
            raise ValueError(f"backbone {backbone!r} has no ImageNet weights; set pretrained_backbone_weights to null")
        return IMAGENET_WEIGHTS[backbone]
    return weights


def is_weights_file(weights: str) -> bool:
    """Whether a ``pretrained_backbone_weights`` value names a local file rather than torchvision weights."""
    return weights.endswith(WEIGHT_FILE_SUFFIXES) or "/" in weights or Path(weights).exists()


def check_weights(backbone: str, weights: str | None) -> None:
    """Validate a ``pretrained_backbone_weights`` value for ``backbone`` without loading anything."""
    if backbone not in BACKBONES:
        raise ValueError(f"unknown backbone {backbone!r}; choose one of {BACKBONES}")
    if backbone == "pilotnet" and weights is not None:
        raise ValueError(f"pilotnet is trained from scratch; got pretrained_backbone_weights={weights!r}, use null")
    name = weights_name(backbone, weights)
    if name is None or is_weights_file(name):
        return
    try:
        torchvision.models.get_weight(name)
    except (ValueError, KeyError, AttributeError) as error:
        raise ValueError(f"unknown torchvision weights {name!r}: {error}") from error
    if name.split(".")[0].lower() != f"{backbone}_weights":
        raise ValueError(f"weights {name!r} do not belong to backbone {backbone!r}")


def build_encoder(backbone: str, image_shape: tuple[int, int, int], weights: str | None, frozen_units: int) -> Encoder:
    """Build the encoder for (C, H, W) images, loading ``weights`` (torchvision name, "imagenet", file or None)."""
    check_weights(backbone, weights)
    if backbone == "pilotnet":
        return _pilotnet(image_shape, frozen_units)
    resnet = getattr(torchvision.models, backbone)(weights=None)
    name = weights_name(backbone, weights)
    if name is not None:
        _load_into(resnet, backbone, name)
    stem = nn.Sequential(resnet.conv1, resnet.bn1, resnet.relu, resnet.maxpool)
    blocks = [block for layer in (resnet.layer1, resnet.layer2, resnet.layer3, resnet.layer4) for block in layer]
    head = nn.Sequential(resnet.avgpool, nn.Flatten())
    return Encoder([stem, *blocks], head, resnet.fc.in_features, frozen_units)


def check_encoder(backbone: str, image_shape: tuple[int, int, int], weights: str | None) -> None:
    """Refuse what :func:`build_encoder` would fail on, without building it or loading weights into it: images too
    small for pilotnet, a weights file that is missing, unreadable or of another architecture (only its tensor
    shapes are read), torchvision weights that are neither cached nor downloadable (fetched into torch's cache
    here, as the policy would fetch them). Raises ``ValueError``, ``FileNotFoundError`` or ``RuntimeError``."""
    check_weights(backbone, weights)
    if backbone == "pilotnet":
        _pilotnet_feature_size(image_shape)
        return
    name = weights_name(backbone, weights)
    if name is None:
        return
    if is_weights_file(name):
        with torch.device("meta"):
            expected = getattr(torchvision.models, backbone)(weights=None).state_dict()
        _check_architecture(
            {key: tuple(t.shape) for key, t in expected.items()}, _state_dict_shapes(name), backbone, name
        )
        return
    enum = torchvision.models.get_weight(name)
    cached = Path(torch.hub.get_dir()) / "checkpoints" / Path(urlparse(enum.url).path).name
    if not cached.is_file():
        _load_state_dict(name)


def _load_into(resnet: nn.Module, backbone: str, weights: str) -> None:
    """Load ``weights`` into ``resnet``; weights of another architecture raise a ValueError naming both."""
    state = _load_state_dict(weights)
    _check_architecture(
        {key: tuple(t.shape) for key, t in resnet.state_dict().items()},
        {key: tuple(t.shape) for key, t in state.items()},
        backbone,
        weights,
    )
    resnet.load_state_dict(state)


def _check_architecture(expected: dict[str, tuple], found: dict[str, tuple], backbone: str, weights: str) -> None:
    """A ValueError naming the weights and the backbone when ``found``'s tensor shapes are not ``expected``'s."""
    missing = expected.keys() - found.keys()
    unexpected = found.keys() - expected.keys()
    reshaped = [key for key in expected.keys() & found.keys() if found[key] != expected[key]]
    if missing or unexpected or reshaped:
        example = sorted(reshaped or missing or unexpected)[0]
        raise ValueError(
            f"backbone weights {weights} are not {backbone} weights (--policy.backbone): {len(reshaped)} of its "
            f"{len(expected)} tensors have another shape, {len(missing)} are missing, {len(unexpected)} are unexpected "
            f"(first: {example}); pass a torchvision {backbone} state dict"
        )


def _state_dict_shapes(weights: str) -> dict[str, tuple]:
    """The tensor shapes of a weights file, read without loading its tensors (safetensors header, mmap)."""
    path = Path(weights).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"backbone weights file {path} does not exist (--policy.pretrained_backbone_weights)")
    try:
        if path.suffix == ".safetensors":
            with safe_open(path, framework="pt") as f:
                return {key: tuple(f.get_slice(key).get_shape()) for key in f.keys()}  # noqa: SIM118 (not iterable)
        state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        return {key: tuple(value.shape) for key, value in state.items()}
    except Exception as error:  # safetensors, torch and pickle raise several types for a damaged file
        raise ValueError(
            f"backbone weights file {path} is unreadable ({error}); download it again "
            "(--policy.pretrained_backbone_weights)"
        ) from None


def _load_state_dict(weights: str) -> dict[str, Tensor]:
    if is_weights_file(weights):
        path = Path(weights).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"backbone weights file {path} does not exist")
        if path.suffix == ".safetensors":
            return load_file(path)
        return torch.load(path, map_location="cpu", weights_only=True)
    enum = torchvision.models.get_weight(weights)
    try:
        return enum.get_state_dict(progress=False, check_hash=True)
    except (URLError, OSError, RuntimeError) as error:
        raise RuntimeError(
            f"could not fetch the torchvision weights {weights} from {enum.url} ({error}). Without network, "
            "download that file elsewhere and pass its local path as pretrained_backbone_weights, or set "
            "pretrained_backbone_weights to null to train from scratch."
        ) from error


def _pilotnet(image_shape: tuple[int, int, int], frozen_units: int) -> Encoder:
    """The PilotNet / DAVE-2 convolutions (24-36-48 5x5 stride 2, 64-64 3x3), flattened."""
    units = [
        nn.Sequential(nn.Conv2d(c_in, c_out, k, s), nn.ReLU()) for c_in, c_out, k, s in _pilotnet_layout(image_shape)
    ]
    return Encoder(units, nn.Flatten(), _pilotnet_feature_size(image_shape), frozen_units)


def _pilotnet_layout(image_shape: tuple[int, int, int]) -> list[tuple[int, int, int, int]]:
    """(in channels, out channels, kernel, stride) of each PilotNet convolution."""
    return [(image_shape[0], 24, 5, 2), (24, 36, 5, 2), (36, 48, 5, 2), (48, 64, 3, 1), (64, 64, 3, 1)]


def _pilotnet_feature_size(image_shape: tuple[int, int, int]) -> int:
    """The flattened size of PilotNet's last feature map; a ValueError for images too small to reach it."""
    _, height, width = image_shape
    size_h, size_w = height, width
    for _, _, kernel, stride in _pilotnet_layout(image_shape):
        size_h, size_w = (size_h - kernel) // stride + 1, (size_w - kernel) // stride + 1
    if size_h < 1 or size_w < 1:
        raise ValueError(f"images of {height}x{width} are too small for pilotnet (at least 61x61 pixels)")
    return 64 * size_h * size_w
