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

    def _query_key(self, x, y, rope_x, rope_y) -> tuple[torch.Tensor, torch.Tensor]:
        dt = weight_dtype(self.projq)
        q = _heads(self.projq(x.to(dt)), self.num_heads)
        k = _heads(self.projk(y.to(dt)), self.num_heads)
        if rope_x is not None:
            q = apply_rope(q, rope_x)
        if rope_y is not None:
            k = apply_rope(k, rope_y)
        return q, k

    def forward(
        self,
        x: torch.Tensor,
        y: torch.Tensor,
        rope_x: RopeTable | None = None,
        rope_y: RopeTable | None = None,
    ) -> torch.Tensor:
        b, n, c = x.shape
        q, k = self._query_key(x, y, rope_x, rope_y)
        v = _heads(self.projv(y.to(weight_dtype(self.projv))), self.num_heads)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, n, c)).to(x.dtype)

    def logits(
        self,
        x: torch.Tensor,
        y: torch.Tensor,
        rope_x: RopeTable | None = None,
        rope_y: RopeTable | None = None,
    ) -> torch.Tensor:
        """The attention scores ``(B, heads, N_x, N_y)`` before the softmax, as ``forward`` uses
        them (``q k^T / sqrt(head_dim)``); for losses on where a query looks."""
        q, k = self._query_key(x, y, rope_x, rope_y)
        return q @ k.transpose(-1, -2) * q.shape[-1] ** -0.5
