"""caril-eval as a pipeline of stages, each a module with one job, run in order on one
:class:`~caril_policy.evaluation.state.Evaluation` of a checked plan:

load runs -> offline predictions and quality -> arm contexts -> closed-loop jobs -> statistics
-> results.json -> report and figures.

A run writes into ``<output>.partial``, which replaces ``output`` only when every stage is done; a run that
fails removes it, but keeps its finished closed-loop jobs in ``<output>.jobs`` for the rerun
(:mod:`~caril_policy.evaluation.closed_loop.job_cache`), which is removed once the output is in place.
"""

import shutil
import time
from collections.abc import Callable, Sequence

from caril_policy.evaluation.analysis.checkpoint_results import analyse
from caril_policy.evaluation.closed_loop.contexts import build_contexts
from caril_policy.evaluation.closed_loop.job_cache import cache_dir_for
from caril_policy.evaluation.closed_loop.jobs import drive
from caril_policy.evaluation.loading import load_runs
from caril_policy.evaluation.offline.predictions import predict_offline
from caril_policy.evaluation.plan import EvalPlan
from caril_policy.evaluation.reporting.report_and_figures import write_report_and_figures
from caril_policy.evaluation.reporting.results_file import write_results
from caril_policy.evaluation.state import Evaluation

Stage = Callable[[Evaluation], None]
STAGES: tuple[Stage, ...] = (
    load_runs,
    predict_offline,
    build_contexts,
    drive,
    analyse,
    write_results,
    write_report_and_figures,
)


def run_pipeline(plan: EvalPlan, stages: Sequence[Stage] | None = None) -> dict:
    """Every stage (default :data:`STAGES`) in order; the results (results.json's content) and the seconds."""
    output = plan.output.with_name(plan.output.name + ".partial")  # the old output stays until this one is done
    shutil.rmtree(output, ignore_errors=True)
    output.mkdir(parents=True)
    started = time.perf_counter()
    evaluation = Evaluation(plan, output)
    try:
        for stage in STAGES if stages is None else stages:
            stage(evaluation)
    except BaseException:
        shutil.rmtree(output, ignore_errors=True)  # nothing half-done left beside the output
        raise
    if plan.output.exists():
        shutil.rmtree(plan.output)
    output.rename(plan.output)
    shutil.rmtree(cache_dir_for(plan.output), ignore_errors=True)
    return {"results": evaluation.results, "seconds": round(time.perf_counter() - started, 1)}
