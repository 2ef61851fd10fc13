"""DPT dense-prediction head (Ranftl et al.) in the layout DUSt3R's checkpoints use.

Tokens from four transformer layers are reshaped to grids, brought to strides 4/8/16/32 of
the image (``act_postprocess``), projected to ``feature_dim`` (``scratch.layer{k}_rn``) and
fused coarse-to-fine by four ``refinenet`` blocks; ``head`` upsamples to full resolution.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


def upsample2x(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class Upsample2x(nn.Module):
    """Parameter-free bilinear x2 (``align_corners=True``), a module so Sequential indices match."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return upsample2x(x)


class ResidualConvUnit(nn.Module):
    """``x + conv2(relu(conv1(relu(x))))``."""

    def __init__(self, dim: int):
        super().__init__()
        self.conv1 = nn.Conv2d(dim, dim, 3, padding=1)
        self.conv2 = nn.Conv2d(dim, dim, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # the inner ReLU in place: conv1's output has no other reader (one full-size buffer fewer)
        return x + self.conv2(self.conv1(F.relu(x)).relu_())


class FusionBlock(nn.Module):
    """Adds a refined skip input (if any), refines, mixes with a 1x1 conv and upsamples x2."""

    def __init__(self, dim: int):
        super().__init__()
        self.out_conv = nn.Conv2d(dim, dim, 1)
        # Unused by the coarsest block (it has no skip input) but present in checkpoints.
        self.resConfUnit1 = ResidualConvUnit(dim)
        self.resConfUnit2 = ResidualConvUnit(dim)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None) -> torch.Tensor:
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        # Upstream mixes after upsampling. A 1x1 conv and a bilinear resize commute exactly (the
        # resize is a per-channel average whose weights sum to 1, so the bias passes through), and
        # mixing first costs a quarter of the FLOPs.
        return upsample2x(self.out_conv(self.resConfUnit2(x)))


class Scratch(nn.Module):
    def __init__(self, layer_dims: Sequence[int], feature_dim: int):
        super().__init__()
        for k, d in enumerate(layer_dims, start=1):
            setattr(self, f"layer{k}_rn", nn.Conv2d(d, feature_dim, 3, padding=1, bias=False))
        # Upstream keeps a second name for the same four convs; checkpoints carry both.
        self.layer_rn = nn.ModuleList([getattr(self, f"layer{k}_rn") for k in range(1, 5)])
        for k in range(1, 5):
            setattr(self, f"refinenet{k}", FusionBlock(feature_dim))


class DPTCore(nn.Module):
    """The DPT network; input: 4 token tensors ``(B, N, C_i)``, output ``(B, num_channels, H, W)``."""

    def __init__(
        self,
        dim_tokens: Sequence[int],
        num_channels: int = 4,
        patch_size: int = 16,
        feature_dim: int = 256,
        last_dim: int = 128,
        layer_dims: Sequence[int] = (96, 192, 384, 768),
    ):
        super().__init__()
        self.patch_size = patch_size
        self.scratch = Scratch(layer_dims, feature_dim)
        self.head = nn.Sequential(
            nn.Conv2d(feature_dim, feature_dim // 2, 3, padding=1),
            Upsample2x(),
            nn.Conv2d(feature_dim // 2, last_dim, 3, padding=1),
            nn.ReLU(inplace=True),  # on the conv's own output, at full image resolution
            nn.Conv2d(last_dim, num_channels, 1),
        )
        d = layer_dims
        self.act_postprocess = nn.ModuleList(
            [
                nn.Sequential(nn.Conv2d(dim_tokens[0], d[0], 1), nn.ConvTranspose2d(d[0], d[0], 4, stride=4)),
                nn.Sequential(nn.Conv2d(dim_tokens[1], d[1], 1), nn.ConvTranspose2d(d[1], d[1], 2, stride=2)),
                nn.Sequential(nn.Conv2d(dim_tokens[2], d[2], 1)),
                nn.Sequential(nn.Conv2d(dim_tokens[3], d[3], 1), nn.Conv2d(d[3], d[3], 3, stride=2, padding=1)),
            ]
        )

    def forward(self, tokens: Sequence[torch.Tensor], image_hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns ``(raw (B, num_channels, H, W), feature (B, last_dim, H, W))``."""
        gh, gw = image_hw[0] // self.patch_size, image_hw[1] // self.patch_size
        maps = []
        for k, t in enumerate(tokens):
            grid = t.transpose(1, 2).reshape(t.shape[0], t.shape[2], gh, gw)
            maps.append(self.scratch.layer_rn[k](self.act_postprocess[k](grid)))
        s = self.scratch
        # The stride-2 conv rounds odd grids up; crop back to the stride-16 map's size.
        path = s.refinenet4(maps[3])[:, :, : maps[2].shape[2], : maps[2].shape[3]]
        path = s.refinenet3(path, maps[2])
        path = s.refinenet2(path, maps[1])
        path = s.refinenet1(path, maps[0])
        feat = self.head[3](self.head[2](self.head[1](self.head[0](path))))
        return self.head[4](feat), feat
