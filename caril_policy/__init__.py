"""CARIL for LeRobot: confidence-aware regression in imitation learning for driving.

Importing this package registers the "caril" policy, the "exponential_decay" LR scheduler, the
driving world's gym id and its LeRobot env config.
"""

from caril_policy import sim
from caril_policy.configuration_caril import CarilConfig
from caril_policy.correction import CorrectionResult, correct_steering
from caril_policy.modeling_caril import CarilNet, CarilPolicy, CarilStep
from caril_policy.processor_caril import make_caril_pre_post_processors
from caril_policy.scheduler import ExponentialDecaySchedulerConfig

__all__ = [
    "CarilConfig",
    "CarilNet",
    "CarilPolicy",
    "CarilStep",
    "CorrectionResult",
    "ExponentialDecaySchedulerConfig",
    "correct_steering",
    "make_caril_pre_post_processors",
    "sim",
]
