"""The one home of CARIL's steering conventions: units, scale, bins, labels and mirroring.

Steering has two units:

* **action units**: what the driving env takes and what datasets store in ``action``: the steering
  angle divided by the env's steering range, in [-1, 1].
* **model units**: ``clip(action * scale, -1, 1)``. The regression head is trained in these units and
  the ``N`` classification bins live here (the paper multiplies by 4 and clips).

Bins are ``N`` equal intervals over [-1, 1] with edges ``e_0 = -1 < ... < e_N = 1``. Bin ``i`` is
``(e_i, e_{i+1}]`` and bin 0 also holds -1, so a value exactly on an inner edge belongs to the lower
bin (ties go to the lowest index, like the right-closed bins of the reference code's labels) and
values outside [-1, 1] fall into the edge bins. Labels and the regression's bin both use
:func:`steering_to_bin`.

Mirroring an image horizontally negates the steering; away from inner edges the class then mirrors
too: ``bin(-y) == N - 1 - bin(y)``.
"""

import math

import torch
from torch import Tensor


def bin_edges(num_bins: int, *, device: torch.device | str | None = None) -> Tensor:
    """Edges ``(num_bins + 1,)`` of ``num_bins`` equal bins over [-1, 1]."""
    if num_bins < 2:
        raise ValueError(f"num_bins must be at least 2, got {num_bins}")
    return torch.linspace(-1.0, 1.0, num_bins + 1, device=device)


def bin_centers(edges: Tensor) -> Tensor:
    """Centre of each bin, ``(N,)``."""
    return (edges[:-1] + edges[1:]) / 2


def steering_to_bin(values: Tensor, edges: Tensor) -> Tensor:
    """Bin index (int64, same shape as ``values``) of model-unit steering values.

    Right-closed bins, inner-edge ties to the lower bin, out-of-range values clipped to the edge bins.
    """
    return torch.bucketize(values.contiguous(), edges[1:-1], right=False)


def to_model_units(action: Tensor, scale: float) -> Tensor:
    """Action-unit steering -> model units: multiply by ``scale`` and clip to [-1, 1]."""
    return (action * scale).clamp(-1.0, 1.0)


def to_action_units(value: Tensor, scale: float) -> Tensor:
    """Model-unit steering -> action units (the inverse of :func:`to_model_units` inside the clip)."""
    return value / scale


def steering_labels(action: Tensor, scale: float, edges: Tensor) -> Tensor:
    """Class label of each action-unit steering value: the bin of its model-unit value."""
    return steering_to_bin(to_model_units(action, scale), edges)


def mirror_steering(values: Tensor) -> Tensor:
    """Steering of the horizontally flipped image."""
    return -values


def mirror_bin(bins: Tensor, num_bins: int) -> Tensor:
    """Class of the horizontally flipped image (exact away from inner edges)."""
    return num_bins - 1 - bins


def saturated_share(action: Tensor, scale: float) -> float:
    """Share of action-unit values that ``scale`` pushes outside [-1, 1] (clipped to the end bins)."""
    return float(((action * scale).abs() > 1.0).float().mean())


SCALE_CANDIDATES = (4.0, 3.0, 2.5, 2.0, 1.75, 1.5, 1.25, 1.0)


def choose_steering_scale(action: Tensor, max_saturated: float = 0.02) -> float:
    """The largest candidate scale (paper: 4) that saturates at most ``max_saturated`` of the labels.

    Falls back to 1.0, which never clips action-unit values.
    """
    if not 0.0 <= max_saturated < 1.0:
        raise ValueError(f"max_saturated must be in [0, 1), got {max_saturated}")
    if action.numel() == 0:
        raise ValueError("cannot choose a steering scale from an empty set of labels")
    for scale in SCALE_CANDIDATES:
        if saturated_share(action, scale) <= max_saturated:
            return scale
    return 1.0


def steering_scale_from_quantiles(low: float, high: float) -> float:
    """The scale for labels known only by two quantiles (a LeRobot dataset's ``q01`` and ``q99`` stats).

    The largest candidate scale that keeps both inside [-1, 1], so at most ~1% of the labels clip at
    each end (at most 2% in all, like :func:`choose_steering_scale`'s default). Labels reaching beyond
    +-1 (actions in other units) get ``1 / max(|low|, |high|)``.
    """
    extent = max(abs(low), abs(high))
    if not (math.isfinite(extent) and extent > 0):
        raise ValueError(f"cannot choose a steering scale from the quantiles {low} and {high}")
    for scale in SCALE_CANDIDATES:
        if scale * extent <= 1.0:
            return scale
    return 1.0 / extent
