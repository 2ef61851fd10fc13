"""Training: the paper's losses, the Mono3R-mini stages (and CroCo pretraining) and the training loop."""

from .loop import TrainConfig, train
from .losses import LossOutput, moge_loss, mono3r_loss, pair_loss, refine_loss
from .stages import (
    MINI_MONOCULAR,
    MINI_PAIRWISE,
    CroCoTask,
    FusionTask,
    Mono3RTask,
    MonocularTask,
    PairwiseTask,
    StageSpec,
)

__all__ = [
    "CroCoTask",
    "FusionTask",
    "LossOutput",
    "MINI_MONOCULAR",
    "MINI_PAIRWISE",
    "MonocularTask",
    "Mono3RTask",
    "PairwiseTask",
    "StageSpec",
    "TrainConfig",
    "moge_loss",
    "mono3r_loss",
    "pair_loss",
    "refine_loss",
    "train",
]
