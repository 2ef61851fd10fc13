"""Winograd F(4x4, 3x3) convolution: equal to a direct conv, refused where it does not apply."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from conftest import assert_close_rel
from torch import nn

from mono3r.models import Refiner
from mono3r.models.cpu_inference import WinogradConv2d, optimize_for_cpu_inference_
from mono3r.models.winograd import supports_winograd, winograd_weights


@pytest.mark.parametrize("padding_mode", ["zeros", "replicate"])
@pytest.mark.parametrize("hw", [(1, 1), (2, 3), (4, 4), (9, 11), (16, 13)])
@pytest.mark.parametrize("bias", [True, False])
def test_winograd_equals_direct_conv(hw, padding_mode, bias):
    g = torch.Generator().manual_seed(hw[0] * 31 + hw[1])
    conv = nn.Conv2d(24, 40, 3, padding=1, bias=bias, padding_mode=padding_mode)
    x = torch.randn(2, 24, *hw, generator=g)
    with torch.inference_mode():
        ref = conv.double()(x.double())
        out = WinogradConv2d(conv.float())(x)
    assert out.shape == ref.shape and out.dtype == torch.float32
    assert out.is_contiguous(memory_format=torch.channels_last)
    assert_close_rel(out, ref, 2e-5, f"winograd {hw} {padding_mode}")  # ~2e-6 measured


def test_winograd_reads_any_memory_format():
    conv = nn.Conv2d(8, 8, 3, padding=1)
    x = torch.randn(1, 8, 10, 7)
    wc = WinogradConv2d(conv)
    with torch.inference_mode():
        a, b = wc(x), wc(x.contiguous(memory_format=torch.channels_last))
        c = wc(x.transpose(2, 3).contiguous().transpose(2, 3))  # H and W strides swapped
        ref = conv(x)
    assert torch.equal(a, b) and torch.equal(a, c)
    assert_close_rel(a, ref, 2e-5, "layouts")


def test_winograd_empty_batch():
    conv = nn.Conv2d(8, 8, 3, padding=1)
    with torch.inference_mode():
        assert WinogradConv2d(conv)(torch.randn(0, 8, 5, 7)).shape == (0, 8, 5, 7)


def test_winograd_weights_layout():
    w = torch.randn(5, 3, 3, 3, dtype=torch.float64)
    u = winograd_weights(w)
    assert u.shape == (36, 3, 5) and u.dtype == torch.float32
    # Transformed position (5, 5) is the filter's corner tap g[2, 2] (the point at infinity).
    assert torch.allclose(u[35].double(), w[:, :, 2, 2].T, atol=1e-7)


def test_winograd_refuses_what_it_cannot_do():
    for conv in (
        nn.Conv2d(4, 4, 3, padding=1, stride=2),
        nn.Conv2d(4, 4, 5, padding=2),
        nn.Conv2d(4, 4, 3, padding=1, groups=2),
        nn.Conv2d(4, 4, 3, padding=1, dilation=2),
        nn.Conv2d(4, 4, 3, padding=1, padding_mode="reflect"),
        nn.Conv2d(4, 4, 3, padding=1).to(torch.bfloat16),
    ):
        assert not supports_winograd(conv)
        with pytest.raises(TypeError, match="float32 3x3"):
            WinogradConv2d(conv)
    wc = WinogradConv2d(nn.Conv2d(4, 4, 3, padding=1))
    with pytest.raises(RuntimeError, match="CPU inference on torch.float32"):
        wc(torch.randn(1, 4, 5, 5, dtype=torch.float64))
    with pytest.raises(RuntimeError, match="autograd"):
        wc(torch.randn(1, 4, 5, 5, requires_grad=True))


def test_conversion_threshold_and_direct_weight_layers():
    """Only convs with enough channels are converted, and never those a module reads as weights
    (the refiner's context conv and GRU gates), whose outputs then still match."""
    torch.manual_seed(0)
    ref = Refiner(stride=2, iters=2).eval()
    nn.init.normal_(ref.delta_head[-1].weight, std=1e-2)
    model = Refiner(stride=2, iters=2)
    model.load_state_dict(ref.state_dict())
    optimize_for_cpu_inference_(model)  # default threshold: 96 channels
    converted = {n for n, m in model.named_modules() if isinstance(m, WinogradConv2d)}
    assert converted == {"cond_encoder.2", "cond_encoder.4"}  # 96 -> 96; the others have 64 channels
    assert all(type(getattr(model, n)) is nn.Conv2d for n in ("context",))
    assert all(type(getattr(model.gru, n)) is nn.Conv2d for n in ("convz", "convr", "convh"))
    few = nn.Sequential(nn.Conv2d(64, 64, 3, padding=1))
    optimize_for_cpu_inference_(few)
    assert type(few[0]) is nn.Conv2d
    off = nn.Sequential(nn.Conv2d(128, 128, 3, padding=1))
    optimize_for_cpu_inference_(off, winograd_min_channels=0)
    assert type(off[0]) is nn.Conv2d

    g = torch.Generator().manual_seed(1)
    b, h, w = 2, 16, 24
    args = dict(
        pts=torch.randn(b, h, w, 3, generator=g) + 3,
        mono=torch.randn(b, h, w, 3, generator=g) + 3,
        mono_feat=torch.randn(b, 64, h, w, generator=g),
        pair_feat=torch.randn(b, 128, h, w, generator=g),
        conf=torch.rand(b, h, w, generator=g) + 1,
        image=torch.rand(b, 3, h, w, generator=g),
        is_ref_view=torch.tensor([True, False]),
        scale=torch.ones(b),
    )
    with torch.inference_mode():
        a, c = ref(**args), model(**args)
    for x, y in zip(a, c):
        assert_close_rel(y - args["pts"], x - args["pts"], 1e-4, "refinement residual")


def test_winograd_conv_in_a_converted_dpt_head_matches_oneDNN():
    """The 256-channel stage the conversion targets, at the size the released model runs it."""
    torch.manual_seed(0)
    conv = nn.Conv2d(256, 256, 3, padding=1)
    x = torch.randn(1, 256, 28, 28).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        ref = F.conv2d(x.double(), conv.weight.double(), conv.bias.double(), padding=1)
        out = WinogradConv2d(conv)(x)
    assert_close_rel(out, ref, 5e-5, "256-channel")
