"""Route similarity (the paper's Frechet, DTW, area between curves, curve length) and driving metrics.

Shape metrics compare the driven trajectory with the lane centre line from the spawn point to the goal,
both trimmed at the goal and resampled by arc length to ``n_points`` points, so numbers do not depend
on speed or control rate, DTW is comparable across runs (it is a sum over the fixed count of points)
and similaritymeasures' quadratic algorithms stay fast. The reference is passed as similaritymeasures'
``exp_data`` and the trajectory as ``num_data``. Discrete Frechet and DTW are similaritymeasures' own
recurrences run one anti-diagonal at a time (:func:`frechet_and_dtw`): the same numbers to the last bit,
~4x faster than its Python double loops (at 100 points: 20 ms a trial against 4 ms, one core).
"""

import numpy as np
from scipy.spatial import distance

SHAPE_METRICS = ("frechet", "dtw", "area", "curve_length")
DEFAULT_POINTS = 200


def resample_by_arc_length(curve: np.ndarray, n_points: int) -> np.ndarray:
    """``n_points`` points equally spaced along the polyline ``curve`` (M, 2), its ends included."""
    curve = np.asarray(curve, dtype=np.float64)
    if curve.ndim != 2 or curve.shape[1] != 2 or len(curve) < 2:
        raise ValueError(f"expected a polyline of shape (M >= 2, 2), got {curve.shape}")
    steps = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    keep = np.concatenate([[True], steps > 1e-9])  # repeated points would stall the interpolation
    curve, arc = curve[keep], np.concatenate([[0.0], np.cumsum(steps[keep[1:]])])
    if arc[-1] <= 0:
        return np.repeat(curve[:1], n_points, axis=0)
    targets = np.linspace(0.0, arc[-1], n_points)
    return np.stack([np.interp(targets, arc, curve[:, i]) for i in range(2)], axis=1)


def trim_at_goal(trajectory: np.ndarray, progress: np.ndarray, route_length: float) -> np.ndarray:
    """The trajectory cut where its route progress reaches the goal, the crossing point interpolated
    between the two steps around it (all of it if it never gets there). Without the interpolation the
    last step overshoots the goal by up to one step length, which discrete Frechet would count."""
    progress = np.asarray(progress, dtype=np.float64)
    reached = np.flatnonzero(progress >= route_length)
    if reached.size == 0:
        return trajectory
    first = reached[0]
    if first == 0:
        return trajectory[:1]
    before, after = progress[first - 1], progress[first]
    fraction = (route_length - before) / (after - before)
    crossing = trajectory[first - 1] + fraction * (trajectory[first] - trajectory[first - 1])
    return np.vstack([trajectory[:first], crossing])


def route_similarity(trajectory: np.ndarray, reference: np.ndarray, n_points: int = DEFAULT_POINTS) -> dict[str, float]:
    """Frechet, DTW, area between curves and curve-length measure of a (goal-trimmed) trajectory against
    its reference."""
    import similaritymeasures  # ~1 s to import: only where it is used, so caril-eval --help stays fast

    driven = resample_by_arc_length(trajectory, n_points)
    ideal = resample_by_arc_length(reference, n_points)
    frechet, dtw = frechet_and_dtw(ideal, driven)
    return {
        "frechet": frechet,
        "dtw": dtw,
        "area": float(similaritymeasures.area_between_two_curves(ideal, driven)),
        "curve_length": float(similaritymeasures.curve_length_measure(ideal, driven)),
    }


def frechet_and_dtw(exp_data: np.ndarray, num_data: np.ndarray) -> tuple[float, float]:
    """similaritymeasures' ``frechet_dist`` and ``dtw`` distance (Euclidean), bit for bit: the same point
    distances (scipy's ``cdist``) and, per cell, the same max / min / sum, filled one anti-diagonal at a time
    (each cell needs only the two before it); both tables side by side, cell (i, j) at row ``i * m + j``."""
    cost = distance.cdist(exp_data, num_data, metric="minkowski", p=2)
    n, m = cost.shape
    tables = np.empty((n, m, 2))
    tables[:, 0, 0], tables[0, :, 0] = np.maximum.accumulate(cost[:, 0]), np.maximum.accumulate(cost[0, :])
    tables[:, 0, 1], tables[0, :, 1] = np.cumsum(cost[:, 0]), np.cumsum(cost[0, :])
    flat, cost = tables.reshape(n * m, 2), cost.reshape(n * m)
    for diagonal in range(2, n + m - 1):
        i = np.arange(max(1, diagonal - m + 1), min(n - 1, diagonal - 1) + 1)
        cell = i * m + (diagonal - i)
        best = np.minimum(np.minimum(flat[cell - m], flat[cell - 1]), flat[cell - m - 1])
        here = cost[cell]
        flat[cell, 0] = np.maximum(best[:, 0], here)
        flat[cell, 1] = here + best[:, 1]
    return float(tables[-1, -1, 0]), float(tables[-1, -1, 1])


def driving_metrics(
    lateral_offset: np.ndarray, applied_steering: np.ndarray, cases: np.ndarray, off_road: bool, completion: float
) -> dict[str, float]:
    """Tracking, departure, completion, smoothness (mean |change of applied steering| per step) and the
    share of steps in each correction case."""
    lateral = np.abs(lateral_offset)
    smoothness = float(np.abs(np.diff(applied_steering)).mean()) if len(applied_steering) > 1 else 0.0
    logged = not np.isnan(np.asarray(cases, dtype=float)).all()  # NaN: an arm without CARIL's correction
    shares = {f"case{case}_share": float(np.mean(cases == case)) if logged else np.nan for case in (1, 2, 3, 4)}
    return {
        "mean_abs_lateral": float(lateral.mean()),
        "max_abs_lateral": float(lateral.max()),
        "departure": float(off_road),
        "completion": float(completion),
        "steering_change": smoothness,
        **shares,
    }
