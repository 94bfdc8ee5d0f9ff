"""Stage 4 of caril-eval, closed-loop jobs: every arm x run job of every checkpoint driven (a shared arm
once for all runs), each trial logged under ``trials/``; a row of metrics and the step scores per trial.

Each finished job is kept in ``<output>.jobs/`` (:mod:`~caril_policy.evaluation.closed_loop.job_cache`) until
the output is in place, so that the rerun of a run that failed drives only the jobs that did not finish."""

import pandas as pd
from tqdm import tqdm

from caril_policy.cli_support import StoppedError
from caril_policy.evaluation.closed_loop.arm_names import SHARED_RUN
from caril_policy.evaluation.closed_loop.arms import arm_spec
from caril_policy.evaluation.closed_loop.job_cache import JobCache
from caril_policy.evaluation.closed_loop.job_pool import Job, run_jobs
from caril_policy.evaluation.plan import EvalPlan
from caril_policy.evaluation.state import Evaluation


def checkpoint_jobs(plan: EvalPlan, label: str) -> list[Job]:
    """The arm x run jobs of checkpoint ``label``, in the order of the results (the first run's trials are kept
    for the figures of the final checkpoint)."""
    runs, keep = list(plan.runs), label == plan.labels[-1]
    return [
        Job(index, run, arm, source=runs[0] if run == SHARED_RUN else run, keep=keep and run in (runs[0], SHARED_RUN))
        for arm in plan.protocol.arms
        for index, run in ([(len(runs), SHARED_RUN)] if arm_spec(arm).shared else enumerate(runs))
    ]


def drive(evaluation: Evaluation) -> None:
    plan = evaluation.plan
    cache = JobCache(plan)
    keys = {label: {job: cache.key(label, job) for job in checkpoint_jobs(plan, label)} for label in plan.labels}
    cache.keep_only({key for by_job in keys.values() for key in by_job.values()})
    for label, checkpoint in evaluation.checkpoints.items():
        results = _results(evaluation, label, keys[label], cache)
        checkpoint.rows = pd.DataFrame([row for new_rows, _, _ in results for row in new_rows])
        checkpoint.steps = [step for _, new_steps, _ in results for step in new_steps]
        checkpoint.kept = {key: trials for _, _, new_kept in results for key, trials in new_kept.items()}


def _results(evaluation: Evaluation, label: str, keys: dict[Job, str], cache: JobCache) -> list:
    """Every job's result, in order: the kept ones from ``cache``, the others run (and kept as they finish)."""
    plan, output = evaluation.plan, evaluation.output
    results = {job: cache.load(key, output) for job, key in keys.items()}
    missing = [job for job, result in results.items() if result is None]
    if len(missing) < len(results):
        print(
            f"closed loop {label}: {len(results) - len(missing)} of {len(results)} arm x run jobs kept from an "
            f"earlier try in {cache.root}, {len(missing)} to run"
        )

    def finished(job: Job, result: tuple) -> None:
        cache.store(keys[job], result, output)
        bar.update()

    with tqdm(total=len(missing), desc=f"closed loop {label}", unit="arm x run") as bar:
        try:
            contexts = evaluation.checkpoints[label].contexts
            new = run_jobs(
                missing, contexts, plan.protocol, label, output / "trials", plan.workers, finished, plan.executor
            )
        except StoppedError as error:  # a dead worker: one sentence (cli_support.run_command)
            kept = cache.count()
            where = f"{kept} finished arm x run job{'s are' if kept != 1 else ' is'} kept in {cache.root}"
            raise StoppedError(
                f"{error}; {where if kept else 'none had finished'}: run the same command again to finish"
            ) from error
    results.update(zip(missing, new, strict=True))
    return list(results.values())
