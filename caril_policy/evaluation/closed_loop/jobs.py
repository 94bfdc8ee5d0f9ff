"""Stage 4 of caril-eval, closed-loop jobs: every arm x run job of every checkpoint driven (a shared arm
once for all runs), each trial logged under ``trials/``; a row of metrics and the step scores per trial."""

import pandas as pd
from tqdm import tqdm

from caril_policy.evaluation.closed_loop.arm_names import SHARED_RUN
from caril_policy.evaluation.closed_loop.arms import arm_spec
from caril_policy.evaluation.closed_loop.job_pool import Job, run_jobs
from caril_policy.evaluation.state import Evaluation


def drive(evaluation: Evaluation) -> None:
    plan, protocol = evaluation.plan, evaluation.plan.protocol
    for label, checkpoint in evaluation.checkpoints.items():
        loaded, keep = checkpoint.loaded, checkpoint.keep
        first = next(iter(loaded))
        jobs = [
            Job(index, run, arm, source=first if run == SHARED_RUN else run, keep=keep and run in (first, SHARED_RUN))
            for arm in protocol.arms
            for index, run in ([(len(loaded), SHARED_RUN)] if arm_spec(arm).shared else enumerate(loaded))
        ]
        with tqdm(total=len(jobs), desc=f"closed loop {label}", unit="arm x run") as bar:
            results = run_jobs(
                jobs,
                checkpoint.contexts,
                protocol,
                label,
                evaluation.output / "trials",
                plan.workers,
                bar.update,
                plan.executor,
            )
        checkpoint.rows = pd.DataFrame([row for new_rows, _, _ in results for row in new_rows])
        checkpoint.steps = [step for _, new_steps, _ in results for step in new_steps]
        checkpoint.kept = {key: trials for _, _, new_kept in results for key, trials in new_kept.items()}
