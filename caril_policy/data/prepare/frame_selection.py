"""Which frames and episodes a prepared dataset keeps: per-class balancing and the episode split."""

from __future__ import annotations

import math

import numpy as np


def balance(
    labels: np.ndarray, groups: np.ndarray, cap: int | None, num_bins: int, rng: np.random.Generator
) -> tuple[np.ndarray, dict[str, int]]:
    """Boolean mask keeping at most ``cap`` frames per (group, class); a seeded random choice.

    ``cap=None`` applies the default rule per group: ``ceil(frames in the group / num_bins)``.
    Returns the mask and the cap used for each group.
    """
    keep = np.zeros(len(labels), dtype=bool)
    caps = {}
    for group in sorted(set(groups.tolist())):
        in_group = groups == group
        group_cap = cap if cap is not None else math.ceil(int(in_group.sum()) / num_bins)
        caps[str(group)] = int(group_cap)
        for cls in range(num_bins):
            members = np.flatnonzero(in_group & (labels == cls))
            if len(members) > group_cap:
                members = np.sort(rng.choice(members, size=group_cap, replace=False))
            keep[members] = True
    return keep, caps


def split_episodes(
    episode_towns: dict[int, str],
    train_towns: list[str],
    split_towns: list[str],
    test_fraction: float,
    rng: np.random.Generator,
) -> dict[str, list[int]]:
    """Episode indices of each split; whole episodes only."""
    splits: dict[str, list[int]] = {"train": [], "test": []}
    for town in train_towns:
        splits["train"] += [e for e, t in episode_towns.items() if t == town]
    for town in split_towns:
        episodes = sorted(e for e, t in episode_towns.items() if t == town)
        n_test = min(max(1, round(test_fraction * len(episodes))), len(episodes) - 1)
        order = rng.permutation(len(episodes))
        test = {episodes[i] for i in order[:n_test]}
        splits["test"] += sorted(test)
        splits["train"] += [e for e in episodes if e not in test]
    return {name: sorted(eps) for name, eps in splits.items()}
