"""Multi-view reconstruction: pair graphs, cached inference, global alignment."""

from .align import AlignResult, PairPredictions, global_align
from .pairs import make_pairs

__all__ = ["AlignResult", "PairPredictions", "global_align", "make_pairs"]
