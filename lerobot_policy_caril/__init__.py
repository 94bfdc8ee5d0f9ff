"""Entry point LeRobot imports by distribution name; all the code lives in `caril_policy`.

Importing it registers the "caril" policy, the "exponential_decay" scheduler and the ``caril_driving``
env, makes LeRobot's parser print our config errors in one line, and, inside ``lerobot-train``, refuses a
dataset CARIL cannot use before any work and adds the decoded-frame cache to CARIL's training datasets, and makes
``lerobot-eval`` refuse a driving world the CARIL policy was not trained in
(:mod:`caril_policy.lerobot_patches`).
"""

from caril_policy import register
from caril_policy.lerobot_patches import (
    install_lerobot_eval_world_check,
    install_lerobot_train_dataset_check,
    install_lerobot_train_frame_cache,
    install_one_line_config_errors,
)

register()
install_one_line_config_errors()
install_lerobot_train_dataset_check()
install_lerobot_train_frame_cache()
install_lerobot_eval_world_check()
