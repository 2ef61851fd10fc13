"""Multi-view reconstruction: pair graphs, cached inference, global alignment."""

from .align import AlignResult, PairPredictions, global_align
from .inference import StagedModel, run_pairs
from .pairs import make_pairs
from .reconstruct import load_model, reconstruct, staged_model

__all__ = [
    "AlignResult",
    "PairPredictions",
    "StagedModel",
    "global_align",
    "load_model",
    "make_pairs",
    "reconstruct",
    "run_pairs",
    "staged_model",
]
