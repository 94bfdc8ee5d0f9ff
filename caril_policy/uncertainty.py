"""Uncertainty scores of a CARIL network, as pure tensor functions (model units throughout).

* From one forward pass: CARIL's confidence ``max p``, the entropy of ``p`` and the disagreement
  ``|regression - centre of the most probable bin|`` (the quantity the correction's case 1 / 2 test
  looks at, as a number).
* MC-dropout (:func:`mc_dropout`): ``T`` stochastic passes with the heads' dropout on. Dropout sits only
  in the fully connected layers, so the encoder runs once and only the small MLPs run ``T`` times, on
  the features repeated ``T`` times (one batched call per layer). Masks come from one generator per
  batch row, so a row's draws do not depend on the other rows.
* Deep ensemble: the std of the regression across the networks of several training runs
  (:func:`ensemble_spread`).
* Temperature scaling (:func:`fit_temperature`): the ``T`` that minimises the NLL of ``softmax(logits / T)``
  on a validation set.

:data:`SCORES` is the one list of scores, each oriented so that a HIGHER value means LESS confident.
"""

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from scipy import optimize
from torch import Tensor, nn

from caril_policy.correction import CorrectionResult
from caril_policy.steering import bin_centers

# name -> what it is; every score grows with uncertainty.
SCORES: dict[str, str] = {
    "one_minus_max_p": "1 - max p of the classification head (CARIL's confidence, inverted)",
    "entropy": "entropy of the classification head's probabilities",
    "disagreement": "|regression - centre of the most probable bin| (model units)",
    "mc_std": "std of the regression over MC-dropout passes (model units)",
    "ensemble_std": "std of the regression across the training runs' networks (model units)",
}
TEMPERATURE_BOUNDS = (0.05, 20.0)


def single_pass_scores(regression: Tensor, correction: CorrectionResult, edges: Tensor) -> dict[str, Tensor]:
    """CARIL's own scores of a batch, from the diagnostics the correction decided with: each (B,)."""
    return {
        "one_minus_max_p": 1.0 - correction.confidence,
        "entropy": correction.entropy,
        "disagreement": (regression - bin_centers(edges)[correction.class_bin]).abs(),
    }


def _dropout_mlp(layers: nn.Sequential, x: Tensor, mask) -> Tensor:
    """``layers`` applied with each ``nn.Dropout`` replaced by multiplying with ``mask(width, p)``."""
    for layer in layers:
        if isinstance(layer, nn.Dropout):
            x = x * mask(x.shape[-1], layer.p) if layer.p > 0 else x
        elif isinstance(layer, nn.Sequential):
            x = _dropout_mlp(layer, x, mask)
        else:
            x = layer(x)
    return x


@torch.no_grad()
def mc_dropout(
    net: nn.Module, images: Tensor, passes: int, generators: Sequence[torch.Generator], encoded: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """``passes`` dropout samples of a :class:`~caril_policy.modeling_caril.CarilNet` on ``images`` (B, ...):
    regressions (passes, B) and class probabilities (passes, B, N). Row b's masks come from
    ``generators[b]``; the network's own modules stay in eval mode. ``encoded``: the encoder's output on
    ``images`` when the caller has it already (the dropout is after the encoder)."""
    if passes < 1:
        raise ValueError(f"passes must be at least 1, got {passes}")
    if len(generators) != len(images):
        raise ValueError(f"expected one generator per image ({len(images)}), got {len(generators)}")
    features = net.encoder(images) if encoded is None else encoded
    batch = len(images)

    def mask(width: int, p: float) -> Tensor:
        return _masks(generators, passes, width, p, features)

    repeated = features.unsqueeze(0).expand(passes, *features.shape).reshape(passes * batch, -1)
    shared = _dropout_mlp(net.trunk, repeated, mask)
    regression = _dropout_mlp(net.regression_head, shared, mask).reshape(passes, batch)
    logits = _dropout_mlp(net.classification_head, shared, mask).reshape(passes, batch, -1)
    return regression, logits.softmax(dim=-1)


def _masks(generators, passes: int, width: int, p: float, like: Tensor) -> Tensor:
    """(passes * B, width) inverted-dropout masks, pass-major like the repeated batch; row b's from
    ``generators[b]``."""
    keep = torch.stack(
        [torch.rand((passes, width), generator=g, device=like.device, dtype=like.dtype) >= p for g in generators],
        dim=1,
    )
    return keep.reshape(passes * len(generators), width).to(like.dtype) / (1.0 - p)


def ensemble_spread(regressions: Tensor) -> tuple[Tensor, Tensor]:
    """Mean and (population) std over the first dimension of stacked regressions (K, B)."""
    return regressions.mean(dim=0), regressions.std(dim=0, correction=0)


def fit_temperature(logits: np.ndarray, labels: np.ndarray) -> float:
    """The temperature minimising the NLL of ``softmax(logits / T)`` for ``labels`` (bounded search
    over log T in ``TEMPERATURE_BOUNDS``)."""
    logits_t, labels_t = torch.as_tensor(logits, dtype=torch.float64), torch.as_tensor(labels, dtype=torch.long)
    if len(labels_t) == 0:
        raise ValueError("temperature scaling needs at least one labelled frame")

    def nll(log_t: float) -> float:
        return float(F.cross_entropy(logits_t / np.exp(log_t), labels_t))

    low, high = np.log(TEMPERATURE_BOUNDS)
    result = optimize.minimize_scalar(nll, bounds=(low, high), method="bounded", options={"xatol": 1e-4})
    return float(np.exp(result.x))
