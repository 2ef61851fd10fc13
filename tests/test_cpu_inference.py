"""Packed-weight CPU inference: same numbers as the plain model, clear refusals otherwise."""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F
from conftest import assert_close_rel, parity_file, tiny_checkpoints
from torch import nn

from mono3r.checkpoints import load_monocular, load_pairwise
from mono3r.models import Mono3R
from mono3r.models.cpu_inference import (
    PackedLinear,
    WinogradConv2d,
    bf16_packing_available,
    cpu_packing_available,
    optimize_for_cpu_inference_,
)

# This project's CPUs are x86 with MKL and oneDNN; a build without them would test nothing here.
assert cpu_packing_available(), "this PyTorch build lacks MKL/oneDNN: the packed CPU kernels cannot be tested"


@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("shape", [(1, 64), (257, 64), (2, 196, 64), (3, 5, 7, 64)])
def test_packed_linear_fp32_equals_linear(shape, bias):
    torch.manual_seed(0)
    lin = nn.Linear(64, 96, bias=bias)
    x = torch.randn(shape)
    with torch.inference_mode():
        out = PackedLinear(lin)(x)
        ref = F.linear(x, lin.weight, lin.bias)
    assert out.shape == ref.shape and out.dtype == torch.float32
    assert_close_rel(out, ref, 1e-6, "packed fp32")


def test_packed_linear_bf16_equals_linear():
    torch.manual_seed(0)
    lin = nn.Linear(128, 256).to(torch.bfloat16)
    x = torch.randn(2, 40, 128).to(torch.bfloat16)
    if not bf16_packing_available():
        # An AVX2-only CPU: packing is refused by name, and the converter leaves bf16 linears alone.
        with pytest.raises(RuntimeError, match="no oneDNN bfloat16 GEMM"):
            PackedLinear(lin)
        seq = nn.Sequential(nn.Linear(256, 256).to(torch.bfloat16), nn.Linear(256, 256))
        assert optimize_for_cpu_inference_(seq, min_features=1) == (1 if cpu_packing_available() else 0)
        assert type(seq[0]) is nn.Linear
        return
    with torch.inference_mode():
        out = PackedLinear(lin)(x)
        ref = F.linear(x.float(), lin.weight.float(), lin.bias.float())
    assert out.dtype == torch.bfloat16
    assert_close_rel(out, ref, 1e-2, "packed bf16")  # bf16 output rounding only


def test_packed_linear_refuses_what_it_cannot_do():
    lin = PackedLinear(nn.Linear(16, 16))
    with pytest.raises(RuntimeError, match="CPU inference on torch.float32"):
        lin(torch.randn(2, 16, dtype=torch.float64))
    with pytest.raises(RuntimeError, match="autograd"):
        lin(torch.randn(2, 16, requires_grad=True))
    with pytest.raises(TypeError, match="float32 and bfloat16"):
        PackedLinear(nn.Linear(4, 4).double())
    with pytest.raises(TypeError, match="cannot be copied"):
        copy.deepcopy(nn.Sequential(lin))


def test_shared_layer_is_packed_once():
    shared = nn.Linear(32, 32)
    model = nn.ModuleDict({"a": nn.Sequential(shared), "b": nn.Sequential(shared), "small": nn.Linear(4, 4)})
    assert optimize_for_cpu_inference_(model, min_features=16) == 1
    assert model["a"][0] is model["b"][0] and isinstance(model["a"][0], PackedLinear)
    assert isinstance(model["small"], nn.Linear)  # below min_features: left alone


@pytest.mark.parametrize("name", ["tiny_dpt.pth", "tiny_linear.pth"])
def test_optimized_pairwise_matches_plain(name):
    ref_net = load_pairwise(parity_file("dust3r", "models", name)).eval()
    net = load_pairwise(parity_file("dust3r", "models", name))
    n = optimize_for_cpu_inference_(net, min_features=1, winograd_min_channels=1)
    assert n > 0 and not any(isinstance(m, nn.Linear) for m in net.modules())
    if name == "tiny_dpt.pth":  # every 3x3 stride-1 conv of both DPT heads: layer_rn, 8 RCUs, head
        assert sum(isinstance(m, WinogradConv2d) for m in net.modules()) == 2 * (4 + 8 * 2 + 2)
    g = torch.Generator().manual_seed(0)
    # Portrait second view: the landscape/portrait head path runs too.
    x1, x2 = torch.rand(2, 3, 64, 96, generator=g) * 2 - 1, torch.rand(2, 3, 64, 96, generator=g) * 2 - 1
    ts2 = torch.tensor([[64, 96], [96, 64]])
    with torch.inference_mode():
        a, b = ref_net(x1, x2, true_shape2=ts2), net(x1, x2, true_shape2=ts2)
    for k in ("pts1", "conf1", "pts2", "conf2", "feat1", "feat2"):
        if getattr(a, k) is not None:
            assert_close_rel(getattr(b, k), getattr(a, k), 1e-5, k)  # with Winograd convs: 2e-6 measured


@pytest.mark.parametrize("version", ["tiny_v1", "tiny_v2"])
def test_optimized_monocular_matches_plain(version):
    path = parity_file("moge", version, "model.pt")
    ref_net, net = load_monocular(path).eval(), load_monocular(path)
    assert optimize_for_cpu_inference_(net, min_features=1, winograd_min_channels=1) > 0
    assert any(isinstance(m, WinogradConv2d) for m in net.modules())  # the heads' replicate-padded convs
    x = torch.rand(1, 3, 70, 90, generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        a, b = ref_net(x, 100), net(x, 100)
    assert_close_rel(b.points, a.points, 1e-5, "points")
    assert_close_rel(b.feature, a.feature, 1e-5, "feature")


def test_optimized_mono3r_matches_plain_in_bf16():
    kw = tiny_checkpoints()
    ref_m = Mono3R.from_checkpoints(**kw).eval().half_precision_(torch.bfloat16)
    m = Mono3R.from_checkpoints(**kw).half_precision_(torch.bfloat16)
    optimize_for_cpu_inference_(m, min_features=1)
    g = torch.Generator().manual_seed(2)
    x1, x2 = torch.rand(1, 3, 64, 64, generator=g) * 2 - 1, torch.rand(1, 3, 64, 64, generator=g) * 2 - 1
    with torch.inference_mode():
        a, b = ref_m(x1, x2), m(x1, x2)
    # Same bf16 inputs and weights; only the GEMM kernels' summation order differs.
    assert_close_rel(b.pts1, a.pts1, 2e-2, "pts1")
    assert_close_rel(b.pts2, a.pts2, 2e-2, "pts2")
