"""The confidence-based correction of the CARIL paper (Table II, Algorithm 1) as one pure tensor function.

The policy, the evaluator and the tests all call :func:`correct_steering`; the diagnostics it returns
(confidence, entropy, case, bins) are the ones the decision was made with, never recomputed elsewhere.
Everything is in model units (see :mod:`caril_policy.steering`).

Cases, checked in this order for each batch element:

1. ``confidence >= tau`` and the regression's bin is the class bin or a neighbour: keep the regression.
2. ``confidence >= tau`` otherwise: the class bin's value (``"sampled"``: mean of ``n_samples`` draws of
   ``U(edge[k], edge[k+1])`` as the paper's code runs it; ``"expected"``: the bin centre).
3. ``confidence < low_confidence`` and ``entropy > entropy_threshold``: keep the regression.
4. otherwise: ``"sampled"``: mean of ``n_samples`` draws of ``N(regression, Var(probs))`` where
   ``Var(probs)`` is the population variance of the probability vector (the reference code's choice);
   ``"expected"``: the regression value.

Confidence is ``max(probs)`` with ties going to the lowest class index, entropy is
``-sum(p * log(p + 1e-8))``.
"""

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from caril_policy.steering import bin_centers, steering_to_bin

CorrectionMode = Literal["sampled", "expected"]
CORRECTION_MODES: tuple[str, ...] = ("sampled", "expected")
ENTROPY_EPS = 1e-8


@dataclass(frozen=True)
class CorrectionResult:
    """Corrected steering and the diagnostics it was decided with; every field has shape (B,)."""

    steering: Tensor
    case: Tensor
    confidence: Tensor
    entropy: Tensor
    regression_bin: Tensor
    class_bin: Tensor


def correct_steering(
    regression: Tensor,
    probs: Tensor,
    edges: Tensor,
    *,
    tau: float = 0.9,
    low_confidence: float = 0.5,
    entropy_threshold: float = 1.5,
    n_samples: int = 10,
    mode: CorrectionMode = "sampled",
    generator: torch.Generator | Sequence[torch.Generator] | None = None,
) -> CorrectionResult:
    """Apply Algorithm 1 to a batch: ``regression`` (B,), ``probs`` (B, N), ``edges`` (N + 1,).

    With ``mode="sampled"`` the random draws come from ``generator`` (on the tensors' device), so a
    seeded generator gives reproducible output; draws are made for every element whatever its case, so
    the random stream does not depend on the cases. A sequence of B generators gives each row a stream
    of its own (row i draws its uniforms, then its normals, from ``generator[i]``), so a row's result
    does not depend on the other rows of the batch.
    """
    _check_inputs(regression, probs, edges, mode, n_samples, generator)
    confidence, class_bin = probs.max(dim=1)
    entropy = -torch.xlogy(probs, probs + ENTROPY_EPS).sum(dim=1)
    regression_bin = steering_to_bin(regression, edges)

    confident = confidence >= tau
    aligned = (regression_bin - class_bin).abs() <= 1
    uncertain = (confidence < low_confidence) & (entropy > entropy_threshold)
    case = torch.where(
        confident,
        torch.where(aligned, 1, 2),
        torch.where(uncertain, 3, 4),
    )

    if mode == "sampled":
        uniform, normal = _draws(regression, n_samples, generator)
        bin_value = torch.lerp(edges[class_bin], edges[class_bin + 1], uniform.mean(dim=1))
        jittered = torch.addcmul(regression, probs.std(dim=1, correction=0), normal.mean(dim=1))
    else:
        bin_value = bin_centers(edges)[class_bin]
        jittered = regression

    steering = torch.where(
        confident,
        torch.where(aligned, regression, bin_value),
        torch.where(uncertain, regression, jittered),
    )
    return CorrectionResult(steering, case, confidence, entropy, regression_bin, class_bin)


def _draws(regression: Tensor, n_samples: int, generator) -> tuple[Tensor, Tensor]:
    """(B, n_samples) uniform and normal draws, from one generator or from one per row."""
    options = {"device": regression.device, "dtype": regression.dtype}
    if generator is None or isinstance(generator, torch.Generator):
        shape = (regression.shape[0], n_samples)
        return torch.rand(shape, generator=generator, **options), torch.randn(shape, generator=generator, **options)
    rows = [
        (torch.rand(n_samples, generator=g, **options), torch.randn(n_samples, generator=g, **options))
        for g in generator
    ]
    if not rows:
        empty = torch.empty((0, n_samples), **options)
        return empty, empty
    uniform, normal = zip(*rows, strict=True)
    return torch.stack(uniform), torch.stack(normal)


def _check_inputs(regression: Tensor, probs: Tensor, edges: Tensor, mode: str, n_samples: int, generator) -> None:
    if regression.ndim != 1 or probs.ndim != 2 or probs.shape[0] != regression.shape[0]:
        raise ValueError(
            f"expected regression (B,) and probs (B, N), got {tuple(regression.shape)} and {tuple(probs.shape)}"
        )
    if edges.shape != (probs.shape[1] + 1,):
        raise ValueError(f"expected edges of shape ({probs.shape[1] + 1},), got {tuple(edges.shape)}")
    if mode not in CORRECTION_MODES:
        raise ValueError(f"unknown correction mode {mode!r}; choose one of {CORRECTION_MODES}")
    if n_samples < 1:
        raise ValueError(f"n_samples must be at least 1, got {n_samples}")
    if not (generator is None or isinstance(generator, torch.Generator)) and len(generator) != regression.shape[0]:
        raise ValueError(f"expected one generator per row ({regression.shape[0]}), got {len(generator)}")
