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

Beyond Algorithm 1, :data:`CORRECTION_RULES` names the other ways to join the two heads (``rule`` of
:func:`correct`, the policy's ``correction_rule``), each a pure batched function of the same tensors:

* ``"algorithm1"``: the four cases above (the paper; the default).
* ``"disagreement"`` (:func:`disagreement_gate`): the class expectation (``probs @ bin centres``) where the
  disagreement ``|regression - centre of the most probable bin|`` exceeds ``threshold``, else the regression.
* ``"blend"`` (:func:`confidence_blend`): ``max p * class expectation + (1 - max p) * regression``; with a
  fitted temperature (``correction_temperature``) the weight is the calibrated confidence.
* ``"learned_gate"`` (:func:`learned_gate`): the class expectation where a logistic model of
  (max p, entropy, disagreement) says the class head is the closer one (``gate``: intercept and the three
  coefficients, fitted on validation frames by :func:`caril_policy.correction_fit.fit_gate`), else the
  regression.

Every rule returns a :class:`CorrectionResult` whose diagnostics (confidence, entropy, Algorithm 1's case,
bins) are Algorithm 1's, so the per-step logs of every rule say which case each step was in.
"""

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import torch
from torch import Tensor

from caril_policy.steering import bin_centers, steering_to_bin

CorrectionMode = Literal["sampled", "expected"]
CORRECTION_MODES: tuple[str, ...] = ("sampled", "expected")
ALGORITHM1 = "algorithm1"
CORRECTION_RULES: tuple[str, ...] = (ALGORITHM1, "disagreement", "blend", "learned_gate")
GATE_FEATURES = ("confidence", "entropy", "disagreement")  # the learned gate's inputs, in its coefficients' order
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


@dataclass(frozen=True)
class CorrectionRule:
    """How the two heads are joined: a rule of :data:`CORRECTION_RULES` and its parameters (``threshold``:
    the disagreement gate's, model units; ``gate``: the learned gate's intercept and coefficients of
    :data:`GATE_FEATURES`)."""

    name: str = ALGORITHM1
    threshold: float | None = None
    gate: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.name not in CORRECTION_RULES:
            raise ValueError(f"unknown correction rule {self.name!r}; choose one of {', '.join(CORRECTION_RULES)}")
        if self.name == "disagreement" and not (self.threshold is not None and self.threshold >= 0):
            raise ValueError(f"the disagreement rule needs a threshold >= 0 (model units), got {self.threshold}")
        if self.name == "learned_gate" and (self.gate is None or len(self.gate) != len(GATE_FEATURES) + 1):
            raise ValueError(
                f"the learned_gate rule needs {len(GATE_FEATURES) + 1} gate values (intercept, then "
                f"{', '.join(GATE_FEATURES)}), got {self.gate}: fit them on validation frames (caril-calibrate)"
            )


def class_expectation(probs: Tensor, edges: Tensor) -> Tensor:
    """The classification head's steering estimate: the expected bin centre ``probs @ centres`` (B,)."""
    return probs @ bin_centers(edges)


def disagreement(regression: Tensor, class_bin: Tensor, edges: Tensor) -> Tensor:
    """``|regression - centre of the most probable bin|`` (B,), model units."""
    return (regression - bin_centers(edges)[class_bin]).abs()


def disagreement_gate(regression: Tensor, probs: Tensor, edges: Tensor, threshold: float) -> Tensor:
    """The class expectation where the disagreement exceeds ``threshold``, else the regression."""
    gap = disagreement(regression, probs.argmax(dim=1), edges)
    return torch.where(gap > threshold, class_expectation(probs, edges), regression)


def confidence_blend(regression: Tensor, probs: Tensor, edges: Tensor) -> Tensor:
    """``max p * class expectation + (1 - max p) * regression``."""
    return torch.lerp(regression, class_expectation(probs, edges), probs.max(dim=1).values)


def gate_features(regression: Tensor, probs: Tensor, edges: Tensor) -> Tensor:
    """(B, 3) inputs of the learned gate, :data:`GATE_FEATURES`: max p, entropy, disagreement."""
    confidence, class_bin = probs.max(dim=1)
    entropy = -torch.xlogy(probs, probs + ENTROPY_EPS).sum(dim=1)
    return torch.stack([confidence, entropy, disagreement(regression, class_bin, edges)], dim=1)


def learned_gate(regression: Tensor, probs: Tensor, edges: Tensor, gate: Sequence[float]) -> Tensor:
    """The class expectation where ``intercept + features @ coefficients > 0`` (the logistic model's
    probability that the class head is closer exceeds 1/2), else the regression."""
    weights = torch.as_tensor(gate, dtype=regression.dtype, device=regression.device)
    logit = weights[0] + gate_features(regression, probs, edges) @ weights[1:]
    return torch.where(logit > 0, class_expectation(probs, edges), regression)


def correct(
    regression: Tensor, probs: Tensor, edges: Tensor, rule: CorrectionRule = CorrectionRule(), **algorithm1
) -> CorrectionResult:
    """The steering of ``rule`` with Algorithm 1's diagnostics (``algorithm1``: :func:`correct_steering`'s
    keyword arguments; Algorithm 1 runs for every rule, its draws included, so the random stream does not
    depend on the rule)."""
    result = correct_steering(regression, probs, edges, **algorithm1)
    if rule.name == ALGORITHM1:
        return result
    if rule.name == "disagreement":
        steering = disagreement_gate(regression, probs, edges, rule.threshold)
    elif rule.name == "blend":
        steering = confidence_blend(regression, probs, edges)
    else:
        steering = learned_gate(regression, probs, edges, rule.gate)
    return replace(result, steering=steering)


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
