"""Mixed precision for the transformer layers: half-precision matmuls, float32 everything else."""

from __future__ import annotations

import contextlib

import torch
import torch.utils._pytree
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode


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


# The ops that carry the FLOPs. On a CPU without native half kernels PyTorch runs them in
# bf16 / fp16 through slow reference loops (AVX2 EPYC, 512x512 matmul: 4 ms fp32, 196 ms bf16);
# elementwise ops convert on the fly and are as fast as float32, so they are left alone.
_HEAVY_OPS = {
    torch.ops.aten.mm.default,
    torch.ops.aten.addmm.default,
    torch.ops.aten.bmm.default,
    torch.ops.aten.baddbmm.default,
    torch.ops.aten.convolution.default,
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu.default,
}
_HALF = (torch.bfloat16, torch.float16)


class EmulatedHalfPrecision(TorchDispatchMode):
    """Computes the matmuls, convolutions and attention whose inputs are bf16 / fp16 in float32
    on those rounded inputs, and rounds each result to the dtype the native kernel returns.

    Native half kernels accumulate in float32 and round once on output, so the numbers are
    theirs up to summation order, at float32 speed. Autocast still decides which ops run in
    half precision; this mode sits below it and changes only how those ops are computed.
    """

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        flat = torch.utils._pytree.tree_leaves((args, kwargs))
        if func not in _HEAVY_OPS or not any(isinstance(t, torch.Tensor) and t.dtype in _HALF for t in flat):
            return func(*args, **kwargs)

        def meta(t):
            return t.to("meta") if isinstance(t, torch.Tensor) else t

        def up(t):
            return t.float() if isinstance(t, torch.Tensor) and t.dtype in _HALF else t

        # The native op's output dtypes, from its meta kernel (no data is touched).
        expected = func(*torch.utils._pytree.tree_map(meta, args), **torch.utils._pytree.tree_map(meta, kwargs))
        out = func(*torch.utils._pytree.tree_map(up, args), **torch.utils._pytree.tree_map(up, kwargs))
        return torch.utils._pytree.tree_map(
            lambda o, e: o.to(e.dtype) if isinstance(o, torch.Tensor) else o, out, expected
        )


def half_precision_compute(device: torch.device | str, dtype: torch.dtype | None):
    """A context that makes ``dtype`` (bf16 / fp16) compute fast where the CPU has no native
    kernels for it (:class:`EmulatedHalfPrecision`); a no-op on GPUs, for float32 and where
    the CPU has them."""
    device = torch.device(device)
    if device.type != "cpu" or dtype not in _HALF or cpu_has_native(dtype):
        return contextlib.nullcontext()
    return EmulatedHalfPrecision()
