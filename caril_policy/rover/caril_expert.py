"""The driving world's expert as a LeRobot teleoperator: reads ``GET /caril/expert`` of ``caril-rover-sim``.

Its action is the robot's: ``{"linear_velocity", "angular_velocity"}`` in [-1, 1], the expert's command for the
state the server's cameras show now (the world advances only on ``POST /control``, so within one tick of
LeRobot's loop the observation and this action belong to the same state). A server that does not answer is an
error, never a default action: a recording must not store labels nobody gave.
"""

from __future__ import annotations

from typing import Any

import requests
from lerobot.teleoperators.teleoperator import Teleoperator
from lerobot.utils.errors import DeviceNotConnectedError

from caril_policy.rover.config_caril_expert import CarilExpertConfig

ACTION_KEYS = ("linear_velocity", "angular_velocity")


class CarilExpert(Teleoperator):
    config_class = CarilExpertConfig
    name = "caril_expert"

    def __init__(self, config: CarilExpertConfig):
        super().__init__(config)
        self.config = config
        self._connected = False

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(ACTION_KEYS, float)

    @property
    def feedback_features(self) -> dict:
        return {}

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def is_calibrated(self) -> bool:
        return True

    def connect(self, calibrate: bool = True) -> None:
        self._read()
        self._connected = True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def get_action(self) -> dict[str, float]:
        if not self._connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        return self._read()

    def send_feedback(self, feedback: dict[str, Any]) -> None:
        pass

    def disconnect(self) -> None:
        self._connected = False

    def _read(self) -> dict[str, float]:
        url = f"{self.config.sdk_url.rstrip('/')}/caril/expert"
        try:
            response = requests.get(url, timeout=self.config.timeout_s)
            response.raise_for_status()
            answer = response.json()
            return {key: float(answer[key]) for key in ACTION_KEYS}
        except (requests.RequestException, ValueError, KeyError, TypeError) as error:
            raise DeviceNotConnectedError(
                f"caril_expert: no expert action from {url} ({error}); start the world with caril-rover-sim "
                "or point --teleop.sdk_url at it"
            ) from error
