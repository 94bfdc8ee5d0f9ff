"""Scoring a run of the rover SDK server from its log: departures and completion per episode.

An episode of the log ends at the goal (``goal``, completed), off the lane (``departure``) or at its step
limit (``time_limit``); the episode driving when the server stopped is ``unfinished`` (counted, with its
progress, but neither a departure nor a completion). Episodes that saw no command are left out.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from caril_policy.cli_support import BrokenFileError

OUTCOMES = ("goal", "departure", "time_limit", "unfinished")


@dataclass(frozen=True)
class EpisodeScore:
    episode: int
    road: str
    steps: int
    outcome: str
    progress_fraction: float
    max_abs_lateral_offset: float


def read_log(path: Path) -> list[dict[str, Any]]:
    """The records of a server log; a log cut mid-line (the server killed while writing) loses that line only."""
    records = []
    lines = Path(path).read_text().splitlines()
    for number, line in enumerate(lines, 1):
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if number == len(lines):
                break
            raise BrokenFileError(f"{path}: line {number} is not JSON; is this a caril-rover-sim log?") from None
    if not records or records[0].get("event") != "start":
        raise BrokenFileError(f"{path}: not a caril-rover-sim log (its first record is not the server's start)")
    return records


def score_episodes(records: list[dict[str, Any]]) -> list[EpisodeScore]:
    """One :class:`EpisodeScore` per episode that took at least one step."""
    scores, current = [], None
    for record in records:
        event = record.get("event")
        if event == "episode":
            current = {"episode": record["episode"], "road": record["road"], "steps": 0, "max": 0.0, "progress": 0.0}
        elif event == "step" and current is not None:
            current["steps"] = record["step"]
            current["max"] = max(current["max"], abs(record["lateral_offset"]))
            current["progress"] = record["progress_fraction"]
        elif event == "end" and current is not None:
            scores.append(
                EpisodeScore(
                    record["episode"],
                    record["road"],
                    record["steps"],
                    record["outcome"],
                    record["progress_fraction"],
                    record["max_abs_lateral_offset"],
                )
            )
            current = None
    if current is not None and current["steps"] > 0:
        scores.append(
            EpisodeScore(
                current["episode"], current["road"], current["steps"], "unfinished", current["progress"], current["max"]
            )
        )
    return scores


def summarize(scores: list[EpisodeScore]) -> dict[str, Any]:
    """Counts per outcome, the departure and completion rates over the episodes, steps and mean progress."""
    count = len(scores)
    outcomes = {name: sum(s.outcome == name for s in scores) for name in OUTCOMES}
    return {
        "episodes": count,
        "steps": sum(s.steps for s in scores),
        "outcomes": outcomes,
        "departure_rate": outcomes["departure"] / count if count else None,
        "completion_rate": outcomes["goal"] / count if count else None,
        "mean_progress_fraction": sum(s.progress_fraction for s in scores) / count if count else None,
        "episode_scores": [asdict(s) for s in scores],
    }


def report(summary: dict[str, Any], path: Path) -> str:
    """The summary as the lines ``caril-rover-sim score`` prints."""
    n, outcomes = summary["episodes"], summary["outcomes"]
    if n == 0:
        return f"{path}: no episode took a step"
    lines = [
        f"{path}: {n} episodes, {summary['steps']} steps: {outcomes['departure']} departures "
        f"({summary['departure_rate']:.0%}), {outcomes['goal']} completed ({summary['completion_rate']:.0%}), "
        f"{outcomes['time_limit']} at the step limit, {outcomes['unfinished']} unfinished; "
        f"mean progress {summary['mean_progress_fraction']:.0%}",
        f"{'episode':>7}  {'road':<24} {'steps':>5}  {'outcome':<10} {'progress':>8}  max |offset| [m]",
    ]
    for s in summary["episode_scores"]:
        lines.append(
            f"{s['episode']:>7}  {s['road']:<24} {s['steps']:>5}  {s['outcome']:<10} "
            f"{s['progress_fraction']:>8.0%}  {s['max_abs_lateral_offset']:.2f}"
        )
    return "\n".join(lines)
