"""3x3 convolution by Winograd's minimal filtering F(4x4, 3x3), for float32 CPU inference.

A stride-1 3x3 convolution computes each 4x4 output tile from a 6x6 input tile. Winograd's
algorithm (Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks", 2016) maps the
tile and the filter into a 6x6 transformed domain where the convolution becomes 36 independent
channel-mixing matrix products, then maps back:

    Y = A^T [ (G g G^T) * (B^T d B) ] A            (* elementwise, per channel pair)

With the interpolation points 0, +-1, +-2 and infinity, this takes 36 multiplications per
4x4 tile and channel pair instead of 144: the 36 products are one batched GEMM of
``(tiles x C_in) @ (C_in x C_out)`` with 4x fewer FLOPs than the direct convolution. The two
transforms are GEMMs with fixed 36x36 / 16x36 matrices over a band of tile rows at a time.

Cost and accuracy on this project's 2-core machine (``bench/convs.py``, float32, 2 images): a
256->256 conv at 56x56 takes 12.6 ms instead of oneDNN's direct 23.1 ms, at 28x28 3.0 instead of
5.7; at 224x224 with 128 channels, where the transforms' memory traffic weighs more, 66 instead
of 89 ms; with 64 channels it is no faster. Outputs differ from an exact convolution by 1-2e-5
of their largest magnitude (direct: 1-4e-6), since the transforms amplify rounding; this is
why :func:`~mono3r.models.cpu_inference.optimize_for_cpu_inference_` applies it (as
:class:`~mono3r.models.cpu_inference.WinogradConv2d`) to float32 only: bfloat16 has too few
mantissa bits for these transforms.

Layout: inputs ``(N, C, H, W)`` in any memory format; outputs are channels-last, as oneDNN's
are in the converted models.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import nn

# F(4x4, 3x3) with interpolation points 0, 1, -1, 2, -2, infinity.
_BT = [
    [4, 0, -5, 0, 1, 0],
    [0, -4, -4, 1, 1, 0],
    [0, 4, -4, -1, 1, 0],
    [0, -2, -1, 2, 1, 0],
    [0, 2, -1, -2, 1, 0],
    [0, 4, 0, -5, 0, 1],
]
_G = [
    [1 / 4, 0, 0],
    [-1 / 6, -1 / 6, -1 / 6],
    [-1 / 6, 1 / 6, -1 / 6],
    [1 / 24, 1 / 12, 1 / 6],
    [1 / 24, -1 / 12, 1 / 6],
    [0, 0, 1],
]
_AT = [
    [1, 1, 1, 1, 1, 0],
    [0, 1, -1, 2, -2, 0],
    [0, 1, 1, 4, 4, 0],
    [0, 1, -1, 8, -8, 1],
]
TILE = 4  # output tile side
# Column 1 of A^T is all ones: a value added at transformed position (1, 1) reaches every
# output of the tile unchanged, so the bias is added there, on 1/36 of the products.
_BIAS_SLOT = 1 * 6 + 1
_BAND_BYTES = 4 << 20  # transformed tiles per band of tile rows (see winograd_conv3x3)


def winograd_weights(weight: torch.Tensor) -> torch.Tensor:
    """``(C_out, C_in, 3, 3)`` filters -> ``(36, C_in, C_out)`` transformed ``G g G^T``
    (computed in float64, returned in float32)."""
    g = torch.tensor(_G, dtype=torch.float64)
    o, c = weight.shape[:2]
    # kron(G, G) maps a row-major 3x3 filter to its row-major 6x6 transform.
    u = weight.detach().double().reshape(o * c, 9) @ torch.kron(g, g).T  # (C_out * C_in, 36)
    return u.float().reshape(o, c, 36).permute(2, 1, 0).contiguous()


@functools.cache
def winograd_transforms() -> tuple[torch.Tensor, torch.Tensor]:
    """The tile transforms ``(36, 36)`` input (``B^T . B``) and ``(16, 36)`` output (``A^T . A``),
    float32, acting on row-major flattened tiles. Built once per process; read-only."""
    with torch.inference_mode(False):  # plain tensors, whichever mode the first call is made in
        bt, at = torch.tensor(_BT, dtype=torch.float64), torch.tensor(_AT, dtype=torch.float64)
        # Row-major flattening of a 6x6 (4x4) tile: kron(M, M) applies M along both tile axes.
        return torch.kron(bt, bt).float(), torch.kron(at, at).float()


def winograd_conv3x3(
    x: torch.Tensor,
    u: torch.Tensor,
    bias: torch.Tensor | None,
    padding_mode: str = "zeros",
) -> torch.Tensor:
    """``F.conv2d(x, w, bias, padding=1)`` for ``u = winograd_weights(w)``.

    ``x (N, C_in, H, W)`` float32; ``u (36, C_in, C_out)``; ``padding_mode``: ``'zeros'`` or
    ``'replicate'``. Returns ``(N, C_out, H, W)``, channels-last.
    """
    n, c, h, w = x.shape
    o = u.shape[2]
    in_t, out_t = winograd_transforms()
    th, tw = -(-h // TILE), -(-w // TILE)
    # 1 pixel of padding before, and after enough for whole tiles: those extra rows and
    # columns only reach outputs that are cropped away below.
    if padding_mode == "replicate":
        xp = F.pad(x, (1, TILE * tw + 1 - w, 1, TILE * th + 1 - h), mode="replicate").permute(0, 2, 3, 1)
    else:  # zeros: only the border is filled (F.pad fills the whole buffer, then copies over it)
        xp = x.new_empty(n, TILE * th + 2, TILE * tw + 2, c)
        xp[:, 1 : h + 1, 1 : w + 1].copy_(x.permute(0, 2, 3, 1))
        xp[:, 0].zero_()
        xp[:, h + 1 :].zero_()
        xp[:, 1 : h + 1, 0].zero_()
        xp[:, 1 : h + 1, w + 1 :].zero_()
    s = xp.stride()  # (N, H+, W+, C), in whatever layout F.pad returned
    tiles = xp.as_strided((6, 6, n, th, tw, c), (s[1], s[2], s[0], TILE * s[1], TILE * s[2], s[3]), xp.storage_offset())
    y = x.new_empty(n, th, TILE, tw, TILE, o)
    # Bands of tile rows: the transformed tiles of one band stay in cache, and the temporaries
    # stay small (at 224x224 with 128 channels the whole image's would be 3 x 115 MB).
    rows = max(1, _BAND_BYTES // max(1, 36 * 4 * n * tw * max(c, o)))
    for r0 in range(0, th, rows):
        band = tiles[:, :, :, r0 : r0 + rows]
        rb = band.shape[3]  # tile rows in this band
        p = n * rb * tw
        v = (in_t @ band.reshape(36, p * c)).view(36, p, c)  # B^T d B for every tile
        m = torch.bmm(v, u)  # (36, P, C_out)
        if bias is not None:
            m[_BIAS_SLOT] += bias
        yb = (out_t @ m.view(36, p * o)).view(TILE, TILE, n, rb, tw, o)  # A^T m A
        y[:, r0 : r0 + rows].copy_(yb.permute(2, 3, 0, 4, 1, 5))
    y = y.view(n, TILE * th, TILE * tw, o)
    # A copy only where cropped.
    return y[:, :h, :w].contiguous().permute(0, 3, 1, 2)


def supports_winograd(conv: nn.Module) -> bool:
    """True for the convs :func:`winograd_conv3x3` computes: float32 CPU ``nn.Conv2d`` 3x3,
    stride 1, padding 1, dilation 1, one group, zero or replicate padding."""
    return (
        type(conv) is nn.Conv2d
        and conv.kernel_size == (3, 3)
        and conv.stride == (1, 1)
        and conv.padding == (1, 1)
        and conv.dilation == (1, 1)
        and conv.groups == 1
        and conv.padding_mode in ("zeros", "replicate")
        and conv.weight.dtype == torch.float32
        and conv.weight.device.type == "cpu"
    )
