"""Mixed precision for the transformer layers: half-precision matmuls, float32 everything else."""

from __future__ import annotations

import torch
from torch import nn


def weight_dtype(layer: nn.Module) -> torch.dtype:
    """The dtype a linear layer computes in: ``nn.Linear``'s weight, or the ``dtype`` attribute
    of a packed replacement (:class:`~mono3r.models.cpu_inference.PackedLinear`)."""
    return getattr(layer, "dtype", None) or layer.weight.dtype


def half_precision_matmuls_(module: nn.Module, dtype: torch.dtype) -> nn.Module:
    """Mixed precision, in place: the weights of every linear and conv layer in ``module`` go
    to ``dtype``; norms, layer scales, tokens and embeddings stay float32, and so does the
    residual stream: attention and MLP cast their input to their weights' dtype and their
    output back. Keeping the stream in float32 halves the bf16 error of the pairwise network
    (224, random weights: 2.0e-2 -> 8.4e-3 max relative, measured) for about 7 % more time."""
    for m in module.modules():
        if isinstance(m, (nn.Linear, nn.Conv2d, nn.ConvTranspose2d)):
            m.to(dtype)
    return module


def cpu_has_native(dtype: torch.dtype) -> bool:
    """Whether this CPU computes ``dtype`` matmuls natively (bf16: AMX or AVX512-BF16; fp16:
    AMX-FP16), which is what makes half precision faster than fp32 on CPU."""
    probes = {
        torch.bfloat16: ("_is_amx_tile_supported", "_is_avx512_bf16_supported"),
        torch.float16: ("_is_amx_fp16_supported",),
    }
    return any(getattr(torch.cpu, name, lambda: False)() for name in probes.get(dtype, ()))
