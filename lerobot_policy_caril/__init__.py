"""Entry point LeRobot imports by distribution name; all the code lives in `caril_policy`.

Importing it registers the "caril" policy, the "exponential_decay" scheduler, the ``caril_driving`` env and the
``caril_expert`` teleoperator, and (:mod:`caril_policy.lerobot_patches`): makes LeRobot's parser print our config
errors in one line; inside ``lerobot-train``, refuses a dataset CARIL cannot use before any work and adds the
decoded-frame cache to CARIL's training datasets; makes ``lerobot-eval`` refuse a driving world the CARIL policy
was not trained in; makes the ``earthrover_mini_plus`` robot honour ``--robot.sdk_url``; and inside
``lerobot-rollout``, keeps that robot's action and telemetry features; and lets LeRobot's own ACT train and drive
on CARIL's camera-only datasets with a 1-D action.
"""

from caril_policy import register
from caril_policy.lerobot_patches import (
    install_act_for_driving_datasets,
    install_earthrover_sdk_url,
    install_lerobot_eval_world_check,
    install_lerobot_rollout_rover_features,
    install_lerobot_train_dataset_check,
    install_lerobot_train_frame_cache,
    install_one_line_config_errors,
)

register()
install_one_line_config_errors()
install_lerobot_train_dataset_check()
install_lerobot_train_frame_cache()
install_lerobot_eval_world_check()
install_earthrover_sdk_url()
install_lerobot_rollout_rover_features()
install_act_for_driving_datasets()
