"""Stage 7 of caril-eval, report and figures: the figures (from the results and the final checkpoint's
kept trials) under ``figures/`` and ``report.md`` that shows them."""

from caril_policy.evaluation.reporting.figures import write_figures
from caril_policy.evaluation.reporting.report import write_report
from caril_policy.evaluation.state import Evaluation


def write_report_and_figures(evaluation: Evaluation) -> None:
    last = evaluation.checkpoints[evaluation.plan.labels[-1]]
    output, protocol = evaluation.output, evaluation.plan.protocol
    evaluation.figures = write_figures(evaluation.results, last.kept, protocol, last.tau, output / "figures")
    write_report(evaluation.results, evaluation.figures, output / "report.md")
