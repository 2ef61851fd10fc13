"""Reusable building blocks shared by the pairwise, monocular and refinement networks."""

from .attention import CrossAttention, SelfAttention
from .dpt import DPTCore
from .precision import half_precision_matmuls_, weight_dtype
from .rope import RopeTable, apply_rope, grid_positions, rope_table
from .transformer import DecoderBlock, EncoderBlock, Mlp, layer_norm

__all__ = [
    "CrossAttention",
    "DPTCore",
    "DecoderBlock",
    "EncoderBlock",
    "Mlp",
    "RopeTable",
    "SelfAttention",
    "apply_rope",
    "grid_positions",
    "half_precision_matmuls_",
    "layer_norm",
    "rope_table",
    "weight_dtype",
]
