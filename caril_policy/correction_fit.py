"""The correction rules' parameters, fitted on validation frames (never on evaluation scenarios).

Frames are a checkpoint's predictions on a labelled validation set, as
:func:`caril_policy.evaluation.offline.uncertainty_quality.predict_frames` gives them: ``regression`` and
``target`` (model units) and the classifier's ``logits``, one row per frame.

* :func:`fit_disagreement_threshold`: the disagreement gate's threshold. Candidates are the 0, 5, ..., 100%
  quantiles of the frames' disagreement and 2 (above any disagreement: the regression alone); the one whose
  gate steers closest to the labels (least mean absolute error) wins, ties going to the larger threshold
  (the smaller change from the regression).
* :func:`fit_gate`: the learned gate, scikit-learn's ``LogisticRegression`` (default L2 penalty) of "the
  class expectation is closer to the label than the regression" on (max p, entropy, disagreement).

Both refuse, with one ``ValueError`` naming the problem, fewer than :data:`MIN_FRAMES` frames; the gate also
refuses frames where one head is always the closer one (one class: nothing to learn).
"""

import numpy as np
import torch
from sklearn.linear_model import LogisticRegression

from caril_policy.correction import class_expectation, disagreement, disagreement_gate, gate_features

MIN_FRAMES = 50
THRESHOLD_QUANTILES = np.linspace(0.0, 1.0, 21)
NEVER = 2.0  # no disagreement exceeds the width of the model-unit range


def _tensors(frames: dict, temperature: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    regression = torch.as_tensor(np.asarray(frames["regression"]), dtype=torch.float64)
    probs = (torch.as_tensor(np.asarray(frames["logits"]), dtype=torch.float64) / temperature).softmax(dim=1)
    target = torch.as_tensor(np.asarray(frames["target"]), dtype=torch.float64)
    if len(regression) < MIN_FRAMES:
        raise ValueError(
            f"fitting a correction rule needs at least {MIN_FRAMES} validation frames, got {len(regression)}: "
            "pass a larger validation split (--val-dataset)"
        )
    return regression, probs, target


def fit_disagreement_threshold(frames: dict, edges: torch.Tensor, temperature: float = 1.0) -> float:
    """The disagreement gate's threshold (model units) with the least mean absolute error on ``frames``."""
    regression, probs, target = _tensors(frames, temperature)
    edges = edges.to(torch.float64).cpu()
    gap = disagreement(regression, probs.argmax(dim=1), edges).numpy()
    candidates = sorted({NEVER, *np.quantile(gap, THRESHOLD_QUANTILES).tolist()}, reverse=True)
    best, best_error = NEVER, np.inf
    for threshold in candidates:
        error = float((disagreement_gate(regression, probs, edges, threshold) - target).abs().mean())
        if error < best_error - 1e-12:
            best, best_error = float(threshold), error
    return best


def fit_gate(frames: dict, edges: torch.Tensor, temperature: float = 1.0) -> tuple[float, ...]:
    """The learned gate's (intercept, max p, entropy, disagreement coefficients) fitted on ``frames``."""
    regression, probs, target = _tensors(frames, temperature)
    edges = edges.to(torch.float64).cpu()
    class_closer = ((class_expectation(probs, edges) - target).abs() < (regression - target).abs()).numpy()
    if class_closer.all() or not class_closer.any():
        head = "classification head's expectation" if class_closer.all() else "regression"
        raise ValueError(
            f"cannot fit the learned gate: on all {len(class_closer)} validation frames the {head} is the closer "
            "head (one class): pass a larger, varied validation split (--val-dataset)"
        )
    model = LogisticRegression().fit(gate_features(regression, probs, edges).numpy(), class_closer)
    return (float(model.intercept_[0]), *map(float, model.coef_[0]))
