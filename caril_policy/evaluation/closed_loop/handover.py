"""Hand-over to a safety driver: when an uncertainty score crosses its threshold, the world's expert
drives for at least ``hold`` steps, then hands back (ThriftyDAgger-style fallback).

The threshold comes from a target rate, not by hand: the score's ``1 - rate`` quantile on held-out
validation frames, so about ``rate`` of in-distribution frames would trigger a hand-over. The
``random`` score is the baseline: a uniform draw per step from the trial's own stream, thresholded at
``1 - rate``.
"""

import numpy as np

RANDOM_SCORE = "random"
HANDOVER_STREAM = 0x4A  # the random baseline's stream is derived from the trial's stream seed with this word
DEFAULT_HOLD = 10  # [steps]: 1 s at 10 Hz
# The threshold sweep (target rates on the validation frames): off the training distribution the scores run
# higher, so the low rates are what brings a curve towards expert share 0 (docs/uncertainty-and-handover.md).
DEFAULT_RATES = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.4, 0.6)


def logged_score(diagnostics, name: str):
    """Score ``name`` from per-step diagnostics (a dict of arrays or a trial log), which hold CARIL's
    confidence as ``confidence`` (max p) and every other score under its own name."""
    return 1.0 - diagnostics["confidence"] if name == "one_minus_max_p" else diagnostics[name]


def threshold_for_rate(values: np.ndarray, rate: float) -> float:
    """The score value exceeded by a share ``rate`` of ``values`` (its ``1 - rate`` quantile)."""
    if not 0.0 < rate < 1.0:
        raise ValueError(f"a target intervention rate must be in (0, 1), got {rate}")
    return float(np.quantile(np.asarray(values, dtype=float), 1.0 - rate))


class HandoverArm:
    """Drives with ``base`` (an arm) and hands control to the expert while ``score`` (a diagnostic of
    the base arm, or ``random``) exceeds ``threshold``, for at least ``hold`` steps each time."""

    def __init__(self, base, score: str, threshold: float, hold: int = DEFAULT_HOLD):
        if hold < 1:
            raise ValueError(f"hold must be at least one step, got {hold}")
        self.base, self.score, self.threshold, self.hold = base, score, threshold, hold

    def begin(self, stream_seeds: list[int]) -> None:
        self.base.begin(stream_seeds)
        self.remaining = [0] * len(stream_seeds)
        self.rngs = [np.random.default_rng([seed, HANDOVER_STREAM]) for seed in stream_seeds]

    def act(self, observation: dict, rows: list[int], expert: np.ndarray):
        action, diagnostics = self.base.act(observation, rows, expert)
        if self.score == RANDOM_SCORE:
            scores = np.array([self.rngs[r].random() for r in rows] + [0.0] * (len(action) - len(rows)))
        else:
            scores = logged_score(diagnostics, self.score)
        driving = np.zeros(len(action))
        for j, r in enumerate(rows):
            if scores[j] > self.threshold:
                self.remaining[r] = max(self.remaining[r], self.hold)
            if self.remaining[r] > 0:
                driving[j] = 1.0
                self.remaining[r] -= 1
        action = np.where(driving[:, None] > 0, expert[:, None], action).astype(np.float32)
        return action, diagnostics | {"expert_driving": driving, "policy_action": action[:, 0]}


def handover_metrics(expert_driving: np.ndarray, progress: np.ndarray, fps: int) -> dict[str, float]:
    """Interventions (hand-overs), per km, the share of the distance the expert drove and the mean time
    between the starts of two interventions (NaN with fewer than two). ``progress`` has one more entry
    than ``expert_driving`` (the final state)."""
    driving = np.nan_to_num(np.asarray(expert_driving, dtype=float)) > 0
    starts = np.flatnonzero(driving & ~np.concatenate([[False], driving[:-1]]))
    advance = np.diff(progress)
    distance = max(float(progress[-1] - progress[0]), 1e-9)
    return {
        "interventions": float(len(starts)),
        "interventions_per_km": len(starts) / distance * 1000.0,
        "expert_share": float(advance[driving].sum() / distance) if len(advance) else 0.0,
        "time_between_interventions": float(np.diff(starts).mean() / fps) if len(starts) > 1 else float("nan"),
    }
