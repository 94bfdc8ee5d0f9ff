"""Entry point LeRobot imports by distribution name; all the code lives in `caril_policy`."""

import caril_policy  # noqa: F401  (importing registers the policy, scheduler and env)
