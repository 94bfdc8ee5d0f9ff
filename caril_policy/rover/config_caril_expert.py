"""``--teleop.type=caril_expert``: the driving world's expert as a LeRobot teleoperator (its config).

Registered with LeRobot's ``TeleoperatorConfig`` when this module is imported, which ``caril_policy.register()``
does when LeRobot's ``register_third_party_plugins()`` imports the ``lerobot_policy_caril`` plugin (in
``lerobot-record``, ``lerobot-teleoperate``, ``lerobot-rollout`` ...). LeRobot then builds the device through its
class-name fallback (``make_device_from_device_class``): ``CarilExpertConfig`` -> ``CarilExpert`` in
:mod:`caril_policy.rover.caril_expert`.
"""

from dataclasses import dataclass

from lerobot.teleoperators.config import TeleoperatorConfig

from caril_policy.cli_support import ConfigError


@TeleoperatorConfig.register_subclass("caril_expert")
@dataclass
class CarilExpertConfig(TeleoperatorConfig):
    """Attributes:
    sdk_url: The ``caril-rover-sim`` server whose world expert drives (its ``GET /caril/expert``).
    timeout_s: Seconds to wait for one answer; a late or failed answer stops the recording with an error
        (never a made-up action).
    """

    sdk_url: str = "http://localhost:8000"
    timeout_s: float = 2.0

    def __post_init__(self):
        if not self.timeout_s > 0:
            raise ConfigError(f"--teleop.timeout_s must be positive, got {self.timeout_s}")
