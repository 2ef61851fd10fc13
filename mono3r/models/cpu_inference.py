"""Inference-only weight layouts for x86 CPUs: :func:`optimize_for_cpu_inference_`.

Three changes; the first two are what ``torch.compile``'s CPU "freezing" pass does, applied in
eager mode:

1. Linear layers get pre-packed weights (:class:`PackedLinear`). A GEMM library spends part
   of every call re-arranging the weight matrix into the blocked layout its micro-kernels
   read; packing once, ahead of time, saves that. float32 weights go to MKL's packed-GEMM
   format, bfloat16 weights to oneDNN's blocked format (AMX kernels). On this project's
   2-core Sapphire Rapids machine the ViT-L linear layers go from ~285 to ~335 GFLOP/s in
   float32 and from ~1800 to ~2200 in bfloat16 (isolated GEMMs, ``bench/pairwise.py`` for
   whole networks). The packed copy replaces the weight, so memory does not grow.
2. Convolution weights are stored channels-last, so oneDNN picks its channels-last kernels
   and activations stay channels-last through the conv heads: the DPT head's 3x3 convs go
   from ~230 to ~300 GFLOP/s.
3. float32 3x3 convs with enough channels run by Winograd's F(4x4, 3x3) algorithm
   (:mod:`mono3r.models.winograd`): 4x fewer multiplications, up to 2x faster at the DPT
   head's 256-channel stages.

Results equal the unconverted model to rounding: summation order differs everywhere, and the
Winograd convs' outputs differ from exact ones by 1-2e-5 of their largest magnitude (direct
convs: 1-4e-6). The conversion is one-way: converted layers have no ``weight`` parameter, so
the model can neither be trained nor saved, copied or pickled afterwards. Do those before
converting.
"""

from __future__ import annotations

import collections

import torch
from torch import nn

from .winograd import supports_winograd, winograd_conv3x3, winograd_weights

# The row count the packing is tuned for; any row count is computed correctly.
_PACK_ROWS = 392
# Fewest input and output channels of a conv made a WinogradConv2d: with 64 its transforms cost
# more than they save (bench/convs.py).
WINOGRAD_MIN_CHANNELS = 96


def cpu_packing_available() -> bool:
    """True where the packed kernels exist (x86 builds of PyTorch with MKL and oneDNN)."""
    return torch.backends.mkl.is_available() and torch.backends.mkldnn.is_available()


def bf16_packing_available() -> bool:
    """True where oneDNN has a bfloat16 GEMM for this CPU (AVX-512 BW/VL/DQ or AVX-NE-CONVERT);
    an AVX2-only CPU has none, so its bfloat16 linears stay plain ``nn.Linear``."""
    return cpu_packing_available() and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


class InferenceLayer(nn.Module):
    """Base of the converted layers: CPU inference in one dtype, no autograd; neither copied
    nor pickled (their buffers are library-specific layouts of weights they no longer hold)."""

    dtype: torch.dtype  # what layers.precision.weight_dtype reads of a converted layer

    def _check(self, x: torch.Tensor) -> None:
        if x.dtype != self.dtype or x.device.type != "cpu" or (torch.is_grad_enabled() and x.requires_grad):
            raise RuntimeError(
                f"{type(self).__name__} is for CPU inference on {self.dtype} inputs; got {x.dtype} on {x.device}"
                + (" with autograd" if x.requires_grad else "")
                + " (load a fresh model to train, or to run on another device, precision or under autocast)"
            )

    def __deepcopy__(self, memo):
        # A tensor copy of an opaque packed buffer would not keep its layout.
        raise TypeError("a model converted by optimize_for_cpu_inference_ cannot be copied; copy it before converting")

    def __getstate__(self):
        raise TypeError("a model converted by optimize_for_cpu_inference_ cannot be pickled; save it before converting")


class PackedLinear(InferenceLayer):
    """``y = x W^T + b`` with ``W`` pre-packed; ``x (..., in_features)`` -> ``(..., out_features)``."""

    def __init__(self, linear: nn.Linear):
        super().__init__()
        w = linear.weight.detach()
        self.in_features, self.out_features = linear.in_features, linear.out_features
        self.dtype = w.dtype
        if w.dtype == torch.float32:
            packed = torch.ops.mkl._mkl_reorder_linear_weight(w, _PACK_ROWS)
        elif w.dtype == torch.bfloat16:
            if not bf16_packing_available():
                raise RuntimeError(
                    "PackedLinear: this CPU has no oneDNN bfloat16 GEMM (needs AVX-512 BW/VL/DQ or AVX-NE-CONVERT)"
                )
            packed = torch.ops.mkldnn._reorder_linear_weight(w, _PACK_ROWS)
        else:
            raise TypeError(f"PackedLinear supports float32 and bfloat16 weights, got {w.dtype}")
        self.register_buffer("packed", packed, persistent=False)
        bias = None if linear.bias is None else linear.bias.detach().to(w.dtype)
        self.register_buffer("bias", bias, persistent=False)
        # MKL's entry point reads only the shape of the original weight: a zero-stride view.
        self._shape_only = torch.empty((), dtype=w.dtype).expand(self.out_features, self.in_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x)
        x = x.contiguous()
        if self.dtype == torch.float32:
            rows = x.numel() // self.in_features
            return torch.ops.mkl._mkl_linear(x, self.packed, self._shape_only, self.bias, rows)
        return torch.ops.mkldnn._linear_pointwise(x, self.packed, self.bias, "none", [], "")

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, dtype={self.dtype}"


class WinogradConv2d(InferenceLayer):
    """A float32 ``nn.Conv2d(C_in, C_out, 3, padding=1)`` (stride 1, no dilation or groups; zero
    or replicate padding) by :func:`~mono3r.models.winograd.winograd_conv3x3`.

    Holds the transformed filters instead of the weight: 4x the memory (36 instead of 9 values
    per filter). Outputs are channels-last.
    """

    def __init__(self, conv: nn.Conv2d):
        super().__init__()
        if not supports_winograd(conv):
            raise TypeError(f"WinogradConv2d takes a float32 3x3, stride-1, padding-1 conv without groups, got {conv}")
        self.in_channels, self.out_channels = conv.in_channels, conv.out_channels
        self.padding_mode = conv.padding_mode
        self.dtype = torch.float32
        self.register_buffer("u", winograd_weights(conv.weight), persistent=False)
        bias = None if conv.bias is None else conv.bias.detach().clone()
        self.register_buffer("bias", bias, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x)
        return winograd_conv3x3(x, self.u, self.bias, self.padding_mode)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size=3, padding=1, padding_mode={self.padding_mode}"


def _replace_(module: nn.Module, wanted, make) -> int:
    """Replace every child ``c`` of ``module``'s tree with ``wanted(c)`` true by ``make(c)``;
    returns the number of replacements (a layer under two parents is replaced once)."""
    # (parent, name) pairs, not the layers themselves: each replaced layer's weight is freed
    # as soon as it is swapped out, so the conversion never holds two copies of the model.
    # A module that reads some children's weights itself lists them in ``direct_weight_layers``.
    slots = [
        (parent, name)
        for parent in module.modules()
        for name, child in parent.named_children()
        if wanted(child) and name not in getattr(parent, "direct_weight_layers", ())
    ]
    counts = collections.Counter(id(getattr(p, n)) for p, n in slots)
    shared: dict[int, tuple[nn.Module, nn.Module]] = {}  # keeps a shared layer (and its id) alive until done
    n_made = 0
    for parent, name in slots:
        child = getattr(parent, name)
        if id(child) in shared:
            setattr(parent, name, shared[id(child)][1])
            continue
        new = make(child)
        n_made += 1
        if counts[id(child)] > 1:
            shared[id(child)] = (child, new)
        setattr(parent, name, new)
        del child
    return n_made


def optimize_for_cpu_inference_(
    module: nn.Module, min_features: int = 256, winograd_min_channels: int = WINOGRAD_MIN_CHANNELS
) -> int:
    """Convert ``module`` in place for CPU inference (see the module docstring); puts it in
    eval mode.

    Every CPU ``nn.Linear`` whose weight is float32 or bfloat16 and whose in/out widths are at
    least ``min_features`` becomes a :class:`PackedLinear` (smaller GEMMs are too short for
    packing to pay). Every float32 3x3 stride-1 conv with at least ``winograd_min_channels``
    input and output channels becomes a :class:`WinogradConv2d` (``0`` disables it); the other conv
    weights become channels-last. Returns the number of replaced layers; where
    :func:`cpu_packing_available` is false the linear layers stay as they are, and so do the
    bfloat16 ones where :func:`bf16_packing_available` is false.
    """

    def packable(c: nn.Module) -> bool:
        return (
            isinstance(c, nn.Linear)
            and c.weight.device.type == "cpu"
            and (c.weight.dtype == torch.float32 or (c.weight.dtype == torch.bfloat16 and bf16_packing_available()))
            and min(c.in_features, c.out_features) >= min_features
        )

    def winograd(c: nn.Module) -> bool:
        return (
            winograd_min_channels > 0
            and supports_winograd(c)
            and min(c.in_channels, c.out_channels) >= winograd_min_channels
        )

    module.eval()
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)) and m.weight.device.type == "cpu":
            m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last)
    n_winograd = _replace_(module, winograd, WinogradConv2d)  # pure PyTorch: any CPU
    if not cpu_packing_available():
        return n_winograd
    return n_winograd + _replace_(module, packable, PackedLinear)
