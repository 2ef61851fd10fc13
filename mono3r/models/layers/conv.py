"""Convolutional building blocks of the MoGe heads (and the refinement module)."""

from __future__ import annotations

import torch
from torch import nn


def group_norm(kind: str, channels: int) -> nn.Module:
    """``'group_norm'``: ``channels // 32`` groups; ``'layer_norm'``: one group; ``'none'``: identity."""
    if kind == "group_norm":
        return nn.GroupNorm(channels // 32, channels)
    if kind == "layer_norm":
        return nn.GroupNorm(1, channels)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm {kind!r}")


class ResidualConvBlock(nn.Module):
    """``skip(x) + conv(relu(norm(conv(relu(norm(x))))))`` with replicate padding.

    ``skip`` is identity, or a 1x1 conv when the widths differ. Verified against MoGe v2's
    parity vectors: the identity skip carries the un-rectified input.
    """

    def __init__(
        self, dim_in: int, dim_out: int, dim_hidden: int, in_norm: str = "layer_norm", hidden_norm: str = "group_norm"
    ):
        super().__init__()
        self.layers = nn.Sequential(
            group_norm(in_norm, dim_in),
            nn.ReLU(),
            nn.Conv2d(dim_in, dim_hidden, 3, padding=1, padding_mode="replicate"),
            group_norm(hidden_norm, dim_hidden),
            nn.ReLU(),
            nn.Conv2d(dim_hidden, dim_out, 3, padding=1, padding_mode="replicate"),
        )
        self.skip_connection = nn.Conv2d(dim_in, dim_out, 1) if dim_in != dim_out else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.skip_connection(x) + self.layers(x)


class UpConv(nn.Sequential):
    """x2 upsampling: ``ConvTranspose2d(k=2, s=2)`` (or bilinear) then a 3x3 replicate conv."""

    def __init__(self, dim_in: int, dim_out: int, kind: str = "conv_transpose"):
        if kind == "conv_transpose":
            super().__init__(
                nn.ConvTranspose2d(dim_in, dim_out, 2, stride=2),
                nn.Conv2d(dim_out, dim_out, 3, padding=1, padding_mode="replicate"),
            )
        elif kind == "bilinear":
            super().__init__(
                nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
                nn.Conv2d(dim_in, dim_out, 3, padding=1, padding_mode="replicate"),
            )
        elif kind == "nearest":
            super().__init__(
                nn.Upsample(scale_factor=2, mode="nearest"),
                nn.Conv2d(dim_in, dim_out, 3, padding=1, padding_mode="replicate"),
            )
        else:
            raise ValueError(f"unknown resampler {kind!r}")
