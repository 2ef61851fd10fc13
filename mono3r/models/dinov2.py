"""DINOv2 ViT backbone (Oquab et al.), in the parameter layout of the official hub models.

Pre-norm blocks with LayerScale, a class token, optional register tokens, and a learned
37x37 position table that is resized bicubically to the token grid (with DINOv2's historic
``+0.1`` offset on the scale factor, and no resize for a square 37x37 grid).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .layers import Mlp, SelfAttention, layer_norm
from .layers.patch_embed import PatchEmbed


@dataclass(frozen=True)
class DinoConfig:
    embed_dim: int
    depth: int
    num_heads: int
    patch_size: int = 14
    img_size: int = 518
    mlp_ratio: float = 4.0
    num_register_tokens: int = 0
    interpolate_antialias: bool = False
    interpolate_offset: float = 0.1


def _reg(c: DinoConfig) -> DinoConfig:
    return DinoConfig(
        c.embed_dim, c.depth, c.num_heads, num_register_tokens=4, interpolate_antialias=True, interpolate_offset=0.0
    )


_BASE = {
    "dinov2_vits14": DinoConfig(384, 12, 6),
    "dinov2_vitb14": DinoConfig(768, 12, 12),
    "dinov2_vitl14": DinoConfig(1024, 24, 16),
    # The 96-wide, 5-block backbone of the tiny parity checkpoints in tests/data/parity/moge (from ../shared/parity).
    "dinov2_vitt14_parity": DinoConfig(96, 5, 4),
    # Mono3R-mini's monocular backbone (trained from scratch here, mono3r.train).
    "dinov2_vitmini14": DinoConfig(192, 6, 3),
}
BACKBONES = {**_BASE, **{f"{k}_reg": _reg(v) for k, v in _BASE.items() if "parity" not in k}}


class LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class DinoBlock(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = layer_norm(dim)
        self.attn = SelfAttention(dim, num_heads)
        self.ls1 = LayerScale(dim)
        self.norm2 = layer_norm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DINOv2(nn.Module):
    def __init__(self, cfg: DinoConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.embed_dim
        n_pos = (cfg.img_size // cfg.patch_size) ** 2
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, n_pos + 1, d))
        if cfg.num_register_tokens:
            self.register_tokens = nn.Parameter(torch.zeros(1, cfg.num_register_tokens, d))
        self.mask_token = nn.Parameter(torch.zeros(1, d))  # unused at inference; in checkpoints
        self.patch_embed = PatchEmbed(cfg.patch_size, d)
        self.blocks = nn.ModuleList([DinoBlock(d, cfg.num_heads, cfg.mlp_ratio) for _ in range(cfg.depth)])
        self.norm = layer_norm(d)

    @classmethod
    def from_name(cls, name: str, dims: dict | None = None) -> DINOv2:
        """A backbone of the table, or of any size: ``dims`` gives ``embed_dim``, ``depth``,
        ``num_heads`` (and optionally ``num_register_tokens``, ``mlp_ratio``) for a name the table
        does not list, or overrides a listed one (a MoGe ``model_config`` may carry them as
        ``encoder_dims``)."""
        if dims is None:
            if name not in BACKBONES:
                raise ValueError(
                    f"unknown DINOv2 backbone {name!r}; known: {sorted(BACKBONES)} "
                    "(another size loads with explicit encoder_dims: embed_dim, depth, num_heads)"
                )
            return cls(BACKBONES[name])
        allowed = {"embed_dim", "depth", "num_heads", "num_register_tokens", "mlp_ratio"}
        if not isinstance(dims, dict) or not {"embed_dim", "depth", "num_heads"} <= set(dims) <= allowed:
            raise ValueError(f"encoder_dims {dims!r}: expected a dict with keys from {sorted(allowed)}")
        for k in ("embed_dim", "depth", "num_heads", "num_register_tokens"):
            v = dims.get(k, 0)
            if not isinstance(v, int) or isinstance(v, bool) or not 0 <= v <= 16384:
                raise ValueError(f"encoder_dims[{k!r}] = {v!r}: expected an integer in [0, 16384]")
        if dims["embed_dim"] % max(dims["num_heads"], 1) or dims["num_heads"] < 1 or dims["depth"] < 1:
            raise ValueError(f"encoder_dims {dims!r}: need depth >= 1, num_heads >= 1 dividing embed_dim")
        reg = dims.get("num_register_tokens", 0)
        base = BACKBONES.get(name) or DinoConfig(1, 1, 1)
        return cls(
            DinoConfig(
                dims["embed_dim"],
                dims["depth"],
                dims["num_heads"],
                mlp_ratio=float(dims.get("mlp_ratio", 4.0)),
                num_register_tokens=reg,
                interpolate_antialias=base.interpolate_antialias if name in BACKBONES else bool(reg),
                interpolate_offset=base.interpolate_offset if name in BACKBONES else (0.0 if reg else 0.1),
            )
        )

    def position_embedding(self, rows: int, cols: int) -> torch.Tensor:
        """``(1, 1 + rows*cols, D)`` position table for a ``rows x cols`` token grid."""
        m = int(math.sqrt(self.pos_embed.shape[1] - 1))
        if rows == m and cols == m:
            return self.pos_embed
        table = self.pos_embed.float()
        grid = table[:, 1:].reshape(1, m, m, -1).permute(0, 3, 1, 2)
        off = self.cfg.interpolate_offset
        if off:
            # Upstream passes a scale factor, not a size: the sampling grid depends on it.
            resized = F.interpolate(
                grid,
                scale_factor=((rows + off) / m, (cols + off) / m),
                mode="bicubic",
                antialias=self.cfg.interpolate_antialias,
            )
        else:
            resized = F.interpolate(grid, size=(rows, cols), mode="bicubic", antialias=self.cfg.interpolate_antialias)
        assert resized.shape[-2:] == (rows, cols)
        resized = resized.permute(0, 2, 3, 1).reshape(1, rows * cols, -1)
        return torch.cat([table[:, :1], resized], dim=1).to(self.pos_embed.dtype)

    def intermediate_layers(
        self, img: torch.Tensor, layers: int | list[int]
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Normalised ``(patch_tokens (B, N, D), class_token (B, D))`` after the chosen blocks.

        ``layers``: an int ``n`` takes the last ``n`` blocks; a list takes those block indices.
        ``img`` (B, 3, H, W) with H, W multiples of the patch size, already normalised.
        """
        b, _, h, w = img.shape
        p = self.cfg.patch_size
        # the residual stream is float32 whatever the weights (see half_precision_matmuls_)
        x = self.patch_embed(img.to(self.patch_embed.proj.weight.dtype)).float()
        x = torch.cat([self.cls_token.expand(b, -1, -1), x], dim=1)
        x = x + self.position_embedding(h // p, w // p).to(x.dtype)
        if self.cfg.num_register_tokens:
            x = torch.cat([x[:, :1], self.register_tokens.expand(b, -1, -1), x[:, 1:]], dim=1)
        depth = len(self.blocks)
        take = set(range(depth - layers, depth)) if isinstance(layers, int) else set(layers)
        outs = []
        for i, blk in enumerate(self.blocks):
            x = blk(x)
            if i in take:
                outs.append(x)
        r = 1 + self.cfg.num_register_tokens
        normed = [self.norm(o) for o in outs]
        return [(n[:, r:], n[:, 0]) for n in normed]
