"""Stage 3 of caril-eval, arm contexts: what each run's arms are built from (its checkpoint, every run's,
the fitted temperature, the regression-only baseline, the validation frames for hand-over thresholds, the
correction rules' fits and the ``--policy`` LeRobot policies). Every arm fitted on the validation frames is
built once here, so a fit the frames cannot give (one class, too few frames) is refused before any trial is
driven."""

from caril_policy.evaluation.closed_loop.arms import ArmContext, arm_spec
from caril_policy.evaluation.offline.uncertainty_quality import ensemble_frames
from caril_policy.evaluation.state import Evaluation


def build_contexts(evaluation: Evaluation) -> None:
    plan = evaluation.plan
    for checkpoint in evaluation.checkpoints.values():
        loaded, baselines, validation = checkpoint.loaded, checkpoint.baselines, checkpoint.validation
        members = tuple(loaded.values())
        validation_scores = None
        if validation:
            ensemble = (
                {"ensemble_std": ensemble_frames(list(validation.values()))["ensemble_std"]} if len(loaded) > 1 else {}
            )
            validation_scores = {run: frames | ensemble for run, frames in validation.items()}
        checkpoint.contexts = {
            run: ArmContext(
                policy,
                runs=members,
                temperature=checkpoint.quality["temperature"][run] if validation else None,
                baselines={"regression_only": baselines[run]} if baselines else {},
                mc_passes=plan.mc_passes,
                validation=validation_scores[run] if validation_scores else None,
                hold=plan.handover_hold,
                policies=checkpoint.policies.get(run, {}),
                improved=plan.improved["chosen"] if plan.improved else None,
            )
            for run, policy in loaded.items()
        }
        for context in checkpoint.contexts.values():
            for spec in map(arm_spec, plan.protocol.arms):
                if spec.needs in ("validation", "improved"):
                    spec.build(context)
