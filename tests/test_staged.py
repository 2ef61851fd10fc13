"""Staged multi-view inference: each branch loaded for its phase only, same results."""

from __future__ import annotations

import gc
import weakref

import pytest
import torch
from conftest import assert_close_rel, parity_file, tiny_checkpoints

from mono3r.checkpoints import load_monocular, load_pairwise
from mono3r.checkpoints.mono3r import load_mono3r_part
from mono3r.models import Mono3R, Refiner, RefinerConfig
from mono3r.models.memory import is_released, release_weights_
from mono3r.multiview import make_pairs, run_pairs
from mono3r.multiview.inference import StagedModel
from mono3r.multiview.reconstruct import staged_model


@pytest.fixture(scope="module")
def images():
    g = torch.Generator().manual_seed(0)
    return torch.rand(3, 3, 32, 48, generator=g) * 2 - 1


@pytest.fixture(scope="module")
def mono3r_file(tmp_path_factory):
    torch.manual_seed(0)
    model = Mono3R.from_checkpoints(**tiny_checkpoints())
    torch.nn.init.normal_(model.refiner.delta_head[-1].weight, std=1e-2)  # a refiner that does something
    return model.save(tmp_path_factory.mktemp("ckpt") / "mono3r.safetensors")


def _same(a, b):
    # The parity criterion (max|a - b| <= 1e-5 max|b|): per-element tolerances fail on CPUs whose
    # GEMM kernels sum in another order (AVX2 EPYC: 2.3e-6 where |b| ~ 2).
    for k in ("pts1", "pts2", "conf1", "conf2"):
        assert_close_rel(getattr(a, k), getattr(b, k), 1e-5, k)


def test_staged_mono3r_file_matches_the_whole_model(images, mono3r_file):
    pairs = make_pairs(3, "complete")
    whole = run_pairs(Mono3R.load(mono3r_file), images, pairs, progress=False)
    staged = run_pairs(staged_model(mono3r_file, cpu=False), images, pairs, progress=False)
    _same(staged, whole)
    converted = run_pairs(staged_model(mono3r_file, cpu=True), images, pairs, progress=False)
    _same(converted, whole)


def test_staged_dust3r_alone_matches(images):
    path = parity_file("dust3r", "models", "tiny_dpt.pth")
    pairs = make_pairs(3, "swin-1")
    _same(
        run_pairs(staged_model(path, cpu=False), images, pairs, progress=False),
        run_pairs(load_pairwise(path), images, pairs, progress=False),
    )


def test_each_branch_is_released_after_its_phase(images):
    ck = tiny_checkpoints()
    refs, seen = {}, {}

    def load_mono():
        m = load_monocular(ck["monocular"])
        refs["monocular"] = weakref.ref(m)
        return m

    def load_pw():
        gc.collect()
        seen["monocular gone before the pairwise load"] = refs["monocular"]() is None
        net = load_pairwise(ck["pairwise"])
        refs["pairwise"] = weakref.ref(net)
        return net

    def decode_phase(net):
        seen["encoder released before prepare_decode"] = all(is_released(m) for m in net.encoder_modules())
        seen["prepare_decode before the refiner"] = "decoder kept" not in seen
        return net

    def load_ref(net, mono_dim):
        # by the time the pairs run, the pairwise encoder's weights are gone
        seen["encoder released"] = all(is_released(m) for m in net.encoder_modules())
        seen["decoder kept"] = not is_released(net.dec_blocks)
        return Refiner(RefinerConfig(pair_dim=net.cfg.dpt_last_dim, mono_dim=mono_dim))

    staged = StagedModel(load_pw, load_mono, load_ref, decode_phase)
    pred = run_pairs(staged, images, make_pairs(3, "complete"), progress=False)
    gc.collect()
    assert seen == {
        "monocular gone before the pairwise load": True,
        "encoder released before prepare_decode": True,
        "prepare_decode before the refiner": True,
        "encoder released": True,
        "decoder kept": True,
    }
    assert refs["pairwise"]() is None  # nothing outlives run_pairs
    assert torch.isfinite(pred.pts1).all()
    with pytest.raises(ValueError, match="both load_monocular and load_refiner"):
        run_pairs(StagedModel(load_pw, load_mono), images, make_pairs(3, "complete"), progress=False)


def test_released_encoder_refuses_to_encode(images):
    net = load_pairwise(parity_file("dust3r", "models", "tiny_dpt.pth")).release_encoder_()
    with pytest.raises(RuntimeError, match="released"):
        net.encode(images)
    net2 = release_weights_(load_pairwise(parity_file("dust3r", "models", "tiny_dpt.pth")))
    assert all(p.is_meta for p in net2.parameters()) and is_released(net2)


def test_partial_read_equals_full_load(mono3r_file):
    whole = Mono3R.load(mono3r_file)
    for part in ("pairwise", "monocular", "refiner"):
        got = load_mono3r_part(mono3r_file, part).state_dict()
        ref = getattr(whole, part).state_dict()
        assert got.keys() == ref.keys()
        assert all(torch.equal(got[k], ref[k]) for k in ref)
    with pytest.raises(ValueError, match="expected one of"):
        load_mono3r_part(mono3r_file, "decoder")


def test_staged_cpu_model_converts_the_heads_winograd_convs_after_encoding(images, monkeypatch):
    """The pairwise load converts everything but the heads' Winograd convs (4x their weights'
    memory); those come in prepare_decode, once the encoder's weights are gone."""
    import importlib

    rec = importlib.import_module("mono3r.multiview.reconstruct")
    calls = []
    real = rec.optimize_for_cpu_inference_

    def record(module, **kwargs):
        calls.append((type(module).__name__, kwargs.get("winograd_min_channels", "default")))
        if isinstance(module, torch.nn.Module) and hasattr(module, "encoder_modules"):
            calls.append(("encoder released", all(is_released(m) for m in module.encoder_modules())))
        return real(module, **kwargs)

    monkeypatch.setattr(rec, "optimize_for_cpu_inference_", record)
    staged = staged_model(parity_file("dust3r", "models", "tiny_dpt.pth"))
    run_pairs(staged, images, make_pairs(3, "swin-1"), progress=False)
    assert calls == [
        ("PairwiseNet", 0),
        ("encoder released", False),
        ("PairwiseNet", "default"),
        ("encoder released", True),
    ]


def test_staged_cpu_model_with_winograd_heads_matches_the_plain_one(images, monkeypatch):
    """The tiny DPT heads have too few channels for the default threshold; with every eligible
    conv converted, the staged CPU model still gives the plain model's predictions."""
    import importlib

    rec = importlib.import_module("mono3r.multiview.reconstruct")
    real = rec.optimize_for_cpu_inference_
    kinds = []

    def every_conv(module, **kwargs):
        n = real(module, **{"winograd_min_channels": 1, **kwargs})
        kinds.append(sum(type(m).__name__ == "WinogradConv2d" for m in module.modules()))
        return n

    monkeypatch.setattr(rec, "optimize_for_cpu_inference_", every_conv)
    path = parity_file("dust3r", "models", "tiny_dpt.pth")
    pairs = make_pairs(3, "complete")
    got = run_pairs(staged_model(path), images, pairs, progress=False)
    assert kinds[0] == 0 and kinds[1] > 0  # none at load, the heads' after encoding
    want = run_pairs(load_pairwise(path), images, pairs, progress=False)
    for k in ("pts1", "pts2", "conf1", "conf2"):
        a, b = getattr(got, k), getattr(want, k)
        assert ((a - b).abs().max() / b.abs().max()).item() < 1e-5, k
