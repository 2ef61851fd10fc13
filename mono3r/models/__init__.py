"""Networks. Models know nothing about files: see :mod:`mono3r.checkpoints` for loading."""

from .mono3r import ImageCache, Mono3R, Mono3ROutput, MonoPrediction
from .monocular import MoGeV1, MoGeV2, MonocularInference, MonocularOutput
from .pairwise import PairwiseConfig, PairwiseEncoding, PairwiseNet, PairwiseOutput
from .refine import Refiner, RefinerConfig

__all__ = [
    "ImageCache",
    "MoGeV1",
    "MoGeV2",
    "MonoPrediction",
    "Mono3R",
    "Mono3ROutput",
    "MonocularInference",
    "MonocularOutput",
    "PairwiseConfig",
    "PairwiseEncoding",
    "PairwiseNet",
    "PairwiseOutput",
    "Refiner",
    "RefinerConfig",
]
