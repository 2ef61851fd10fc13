"""Multi-head self- and cross-attention with optional 2D RoPE (CroCo parameter layout)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .precision import weight_dtype
from .rope import RopeTable, apply_rope


def _heads(x: torch.Tensor, num_heads: int) -> torch.Tensor:
    b, n, c = x.shape
    return x.view(b, n, num_heads, c // num_heads).transpose(1, 2)


class SelfAttention(nn.Module):
    """``qkv`` is one Linear whose output is ``[q | k | v]``, heads contiguous inside each.
    Computes in the weights' dtype; returns the input's (see ``half_precision_matmuls_``)."""

    def __init__(self, dim: int, num_heads: int, qkv_bias: bool = True):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, rope: RopeTable | None = None) -> torch.Tensor:
        b, n, c = x.shape
        qkv = (
            self.qkv(x.to(weight_dtype(self.qkv)))
            .view(b, n, 3, self.num_heads, c // self.num_heads)
            .permute(2, 0, 3, 1, 4)
        )
        if rope is not None:
            q, k = apply_rope(qkv[:2], rope).unbind(0)
            v = qkv[2]
        else:
            q, k, v = qkv.unbind(0)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, n, c)).to(x.dtype)


class CrossAttention(nn.Module):
    """Queries from ``x``, keys/values from ``y``; RoPE uses each side's own positions."""

    def __init__(self, dim: int, num_heads: int, qkv_bias: bool = True):
        super().__init__()
        self.num_heads = num_heads
        self.projq = nn.Linear(dim, dim, bias=qkv_bias)
        self.projk = nn.Linear(dim, dim, bias=qkv_bias)
        self.projv = nn.Linear(dim, dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)

    def forward(
        self,
        x: torch.Tensor,
        y: torch.Tensor,
        rope_x: RopeTable | None = None,
        rope_y: RopeTable | None = None,
    ) -> torch.Tensor:
        b, n, c = x.shape
        dt = weight_dtype(self.projq)
        q = _heads(self.projq(x.to(dt)), self.num_heads)
        yd = y.to(dt)
        k = _heads(self.projk(yd), self.num_heads)
        v = _heads(self.projv(yd), self.num_heads)
        if rope_x is not None:
            q = apply_rope(q, rope_x)
        if rope_y is not None:
            k = apply_rope(k, rope_y)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, n, c)).to(x.dtype)
