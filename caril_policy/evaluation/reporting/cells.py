"""Table cells of the report and the README: numbers, intervals, rates, differences in points."""


def departure_rate(results: dict, name: str, arm: str) -> float | None:
    """An arm's departure rate in the condition ``name``, or its mean over the summary levels of the axis
    ``name``; ``None`` where the arm did not drive."""
    if name in results.get("axes", {}):
        return results["axes"][name]["summary"].get(arm, {}).get("mean_departure_rate")
    return results["conditions"].get(name, {}).get("arms", {}).get(arm, {}).get("departure_rate")


def number(value) -> str:
    if value is None:
        return "–"
    return f"{value:.0f}" if abs(value) >= 100 else f"{value:.2f}" if abs(value) >= 1 else f"{value:.3f}"


def interval(stat: dict | None, percent: bool = False) -> str:
    """``mean [low, high]`` of a ``{"mean", "ci95"}`` entry."""
    if not stat or stat.get("mean") is None:
        return "–"
    show = (lambda v: f"{100 * v:.0f}%") if percent else number
    ci = stat.get("ci95")
    return show(stat["mean"]) + (f" [{show(ci[0])}, {show(ci[1])}]" if ci else "")


def rate_cell(arm: dict) -> str:
    low, high = arm["ci95"]
    share = f"{100 * arm['departure_rate']:.0f}% [{100 * low:.0f}, {100 * high:.0f}]"
    return f"{arm['departures']}/{arm['n_trials']} ({share})"


def points(stat: dict | None) -> str:
    """A rate difference ``{"mean", "ci95"}`` in percentage points."""
    if not stat or stat.get("mean") is None:
        return "–"
    ci = stat.get("ci95")
    return f"{100 * stat['mean']:+.0f} pp" + (f" [{100 * ci[0]:+.0f}, {100 * ci[1]:+.0f}]" if ci else "")
