"""Training: the paper's losses and the training loop."""

from .loop import TrainConfig, train
from .losses import LossOutput, mono3r_loss, pair_loss, refine_loss

__all__ = ["LossOutput", "TrainConfig", "mono3r_loss", "pair_loss", "refine_loss", "train"]
