"""The paper's exponential learning-rate decay, registered with LeRobot as scheduler type "exponential_decay".

Registered schedulers are saved in ``train_config.json`` and their state in the checkpoint's training
state, so ``lerobot-train --resume=true`` continues the schedule like LeRobot's own schedulers.
"""

from dataclasses import dataclass

from lerobot.optim.schedulers import LRSchedulerConfig
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR


@LRSchedulerConfig.register_subclass("exponential_decay")
@dataclass
class ExponentialDecaySchedulerConfig(LRSchedulerConfig):
    """``lr = lr0 * decay_rate ** (step / decay_steps)``, stepped every optimizer step (paper eq. 2).

    Paper: decay_rate 0.96, decay_steps 10,000 (Keras ``ExponentialDecay`` without staircase).
    """

    decay_rate: float = 0.96
    decay_steps: int = 10_000
    num_warmup_steps: int | None = None

    def __post_init__(self) -> None:
        if not 0.0 < self.decay_rate <= 1.0:
            raise ValueError(f"decay_rate must be in (0, 1], got {self.decay_rate}")
        if self.decay_steps <= 0:
            raise ValueError(f"decay_steps must be positive, got {self.decay_steps}")
        if self.num_warmup_steps:
            raise ValueError("the exponential decay schedule has no warm-up; leave num_warmup_steps unset")

    def build(self, optimizer: Optimizer, num_training_steps: int) -> LambdaLR:
        decay_rate, decay_steps = self.decay_rate, self.decay_steps
        return LambdaLR(optimizer, lambda step: decay_rate ** (step / decay_steps))
