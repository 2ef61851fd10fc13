"""Freeing a module's weights in place, for pipelines that need a branch only for one phase."""

from __future__ import annotations

import torch
from torch import nn


def release_weights_(module: nn.Module) -> nn.Module:
    """Replace every parameter and buffer of ``module`` by a weightless ``meta`` tensor of the
    same shape and dtype, so its memory is returned once nothing else refers to it. The
    module keeps its structure (and state-dict keys) but cannot run afterwards."""
    for sub in module.modules():
        for name, p in sub._parameters.items():
            if p is not None:
                sub._parameters[name] = nn.Parameter(_meta_like(p), requires_grad=p.requires_grad)
        for name, b in sub._buffers.items():
            if b is not None:
                sub._buffers[name] = _meta_like(b)
    return module


def is_released(module: nn.Module) -> bool:
    """True if any weight of ``module`` was released (or was never loaded)."""
    return any(t.is_meta for t in (*module.parameters(), *module.buffers()))


def _meta_like(t: torch.Tensor) -> torch.Tensor:
    # shape/dtype only: packed (oneDNN) tensors have no strides to copy
    return torch.empty(t.shape, dtype=t.dtype, device="meta")
