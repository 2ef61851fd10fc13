"""Training: losses (and, later, the loop)."""

from .losses import LossOutput, mono3r_loss, pair_loss, refine_loss

__all__ = ["LossOutput", "mono3r_loss", "pair_loss", "refine_loss"]
