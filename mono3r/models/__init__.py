"""Networks. Models know nothing about files: see :mod:`mono3r.checkpoints` for loading."""

from .pairwise import PairwiseConfig, PairwiseEncoding, PairwiseNet, PairwiseOutput

__all__ = ["PairwiseConfig", "PairwiseEncoding", "PairwiseNet", "PairwiseOutput"]
