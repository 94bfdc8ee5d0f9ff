"""Entry point LeRobot imports by distribution name; all the code lives in `caril_policy`.

Importing it registers the "caril" policy, the "exponential_decay" scheduler and the ``caril_driving``
env, and, inside ``lerobot-train``, adds the decoded-frame cache to CARIL's training datasets
(:mod:`caril_policy.lerobot_patches`).
"""

from caril_policy import register
from caril_policy.lerobot_patches import install_lerobot_train_frame_cache

register()
install_lerobot_train_frame_cache()
