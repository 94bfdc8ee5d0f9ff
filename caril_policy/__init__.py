"""CARIL for LeRobot: confidence-aware regression in imitation learning for driving.

The names below load on first use, so the ``caril-*`` commands start without torch or LeRobot.
:func:`register` (run when LeRobot imports the plugin ``lerobot_policy_caril``) registers the "caril"
policy, the "exponential_decay" LR scheduler, the driving world's gym id, its LeRobot env type
``caril_driving`` and the ``caril_expert`` teleoperator (the world's expert behind ``caril-rover-sim``);
importing :mod:`caril_policy.configuration_caril` alone registers the policy and the scheduler,
:mod:`caril_policy.sim.lerobot_env` the env.
"""

import importlib

_EXPORTS = {
    "CarilConfig": "caril_policy.configuration_caril",
    "CarilNet": "caril_policy.modeling_caril",
    "CarilPolicy": "caril_policy.modeling_caril",
    "CarilStep": "caril_policy.modeling_caril",
    "CorrectionResult": "caril_policy.correction",
    "ExponentialDecaySchedulerConfig": "caril_policy.scheduler",
    "correct_steering": "caril_policy.correction",
    "make_caril_pre_post_processors": "caril_policy.processor_caril",
}

__all__ = [*_EXPORTS, "register"]


def register() -> None:
    """Register the policy, the scheduler, the driving env and the expert teleoperator with LeRobot (and the env
    with gymnasium)."""
    importlib.import_module("caril_policy.configuration_caril")
    importlib.import_module("caril_policy.sim.lerobot_env")
    importlib.import_module("caril_policy.rover.config_caril_expert")


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'caril_policy' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value
