"""The figures of a caril-eval run, from its results and the first training run's kept trials."""

from pathlib import Path

from caril_policy.evaluation.closed_loop.arm_names import driving_arms
from caril_policy.evaluation.closed_loop.experiment import Protocol
from caril_policy.evaluation.closed_loop.rollout import Trial
from caril_policy.evaluation.reporting.explain_section import plot_explain
from caril_policy.evaluation.reporting.plots import (
    plot_auroc,
    plot_axis,
    plot_confidence,
    plot_confusion_matrix,
    plot_departures,
    plot_handover,
    plot_reliability,
    plot_risk_coverage,
    plot_scenario_grid,
    plot_trajectories,
    write_camera_gif,
)

TRAJECTORY_PANELS = 3  # roads per condition in the trajectory figure


def write_figures(
    results: dict, trials: dict[tuple[str, str], list[Trial]], protocol: Protocol, tau: float, directory: Path
) -> dict[str, Path]:
    """Departures with intervals (hand-over arms have their own figure), the scenario grid, the confusion
    matrix, reliability, risk-coverage and AUROC of the uncertainty scores, and per condition the
    trajectories on its first roads (every arm), confidence along the first arm's trials and a GIF."""
    final = results["setup"]["final_checkpoint"]
    figures = {
        "departures": plot_departures(results["conditions"], driving_arms(protocol.arms), directory / "departures.png"),
        "scenarios": plot_scenario_grid(
            {
                c.name if c.distribution_changes else c.suite: protocol.condition_scenarios(c)
                for c in protocol.conditions
            },
            directory / "scenarios.png",
        ),
        "confusion_matrix": plot_confusion_matrix(
            results["classification"]["confusion_matrix"], directory / "confusion_matrix.png"
        ),
        "reliability": plot_reliability(results["calibration"], directory / "reliability.png"),
        "risk_coverage": plot_risk_coverage(results["uncertainty"], directory / "risk_coverage.png"),
        "auroc": plot_auroc(results["uncertainty"], directory / "auroc.png"),
    }
    for name, axis in results["axes"].items():
        figures[f"axis_{name}"] = plot_axis(name, axis, driving_arms(protocol.arms), directory / f"axis_{name}.png")
    if results.get("explain"):
        figures["explain"] = plot_explain(results["explain"], directory / "explain.png")
    if results["handover"]:
        condition = results["setup"]["handover_condition"]
        figures["handover"] = plot_handover(results["handover"], condition, directory / "handover.png")
    first_arm = protocol.arms[0]
    for condition in protocol.conditions:
        stem = condition.name.replace(":", "_")  # a level "curvature:2": no colon in a file name
        panels: dict[str, dict[str, list[Trial]]] = {}
        for arm in (a for a in driving_arms(protocol.arms) if (condition.name, a) in trials):
            for trial in trials[(condition.name, arm)]:
                name = trial.scenario.route.name
                if name in panels or len(panels) < TRAJECTORY_PANELS:
                    panels.setdefault(name, {}).setdefault(arm, []).append(trial)
        figures[f"trajectories_{condition.name}"] = plot_trajectories(
            panels, f"{final}, {condition.name}: trajectories", directory / f"trajectories_{stem}.png"
        )
        firsts = {name: by_arm[first_arm][0] for name, by_arm in panels.items()}
        figures[f"confidence_{condition.name}"] = plot_confidence(
            firsts,
            tau,
            f"{final}, {condition.name}: confidence and correction case ({first_arm})",
            directory / f"confidence_{stem}.png",
        )
        recorded = trials[(condition.name, first_arm)][0]
        figures[f"camera_{condition.name}"] = write_camera_gif(recorded, directory / f"camera_{stem}.gif")
    return figures
