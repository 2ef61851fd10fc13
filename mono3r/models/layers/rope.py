"""2D rotary position embedding (RoPE) as used by CroCo / DUSt3R.

Convention: a token at grid position ``(row, col)`` rotates the first half of each head's
channels by ``row`` and the second half by ``col``. Within one half of size ``D``, channel
pairs ``(k, k + D/2)`` rotate with frequency ``base ** (-2k / D)`` (non-interleaved layout).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class RopeTable:
    """Per-token factors, shaped ``(B, 1, N, head_dim)`` to broadcast over heads.

    ``sin`` carries the rotation's sign (negative on the first and third quarters of the
    channels), so that applying it takes one gather and one fused multiply-add.
    """

    cos: torch.Tensor
    sin: torch.Tensor

    def to(self, dtype: torch.dtype) -> RopeTable:
        return RopeTable(self.cos.to(dtype), self.sin.to(dtype))


def rope_table(positions: torch.Tensor, head_dim: int, base: float = 100.0) -> RopeTable:
    """Build the cos/sin factors for integer ``positions`` of shape ``(B, N, 2)``.

    Computed once per image and shared by every attention layer, instead of once per layer.
    """
    if head_dim % 4 != 0:
        raise ValueError(f"2D RoPE needs head_dim divisible by 4, got {head_dim}")
    half = head_dim // 2
    inv_freq = 1.0 / (base ** (torch.arange(0, half, 2, device=positions.device).float() / half))
    ang = positions.float()[..., None] * inv_freq  # (B, N, 2, half/2)
    ang = torch.cat((ang, ang), dim=-1).flatten(-2)  # (B, N, head_dim): [row | col]
    sign = torch.tensor([-1.0, 1.0, -1.0, 1.0], device=positions.device).repeat_interleave(head_dim // 4)
    return RopeTable(cos=ang.cos()[:, None], sin=(ang.sin() * sign)[:, None])


def apply_rope(x: torch.Tensor, table: RopeTable) -> torch.Tensor:
    """Rotate ``x`` of shape ``(..., B, heads, N, head_dim)`` by the table's angles.

    Leading dimensions broadcast, so queries and keys can be rotated in one call.
    """
    q = x.shape[-1] // 4
    a, b, c, d = x.split(q, dim=-1)
    swapped = torch.cat((b, a, d, c), dim=-1)
    return torch.addcmul(x * table.cos.to(x.dtype), swapped, table.sin.to(x.dtype))


def grid_positions(batch: int, h: int, w: int, device=None) -> torch.Tensor:
    """Row-major ``(row, col)`` integer positions of an ``h x w`` token grid: ``(batch, h*w, 2)``."""
    rows = torch.arange(h, device=device).repeat_interleave(w)
    cols = torch.arange(w, device=device).repeat(h)
    return torch.stack((rows, cols), dim=-1)[None].expand(batch, -1, -1)
