"""The paper's ablation variants (``mono3r.models.fusion``): they start as their pairwise network,
train what the paper trains, round-trip through our format and run in the multi-view pipeline."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch
from conftest import REPO_ROOT, tiny_checkpoints

from mono3r.checkpoints import inspect_checkpoint, load_monocular, load_pairwise
from mono3r.checkpoints.mono3r import load_fusion
from mono3r.data import PairDataset, write_dataset
from mono3r.models.fusion import MonoFusionNet, fusion_blocks, mono_input_channels, pooled_tokens
from mono3r.multiview.inference import run_pairs
from mono3r.multiview.reconstruct import load_model
from mono3r.train import FusionTask, StageSpec, TrainConfig, train

FUSIONS = ["input", "decoder"]


@pytest.fixture(scope="module")
def branches():
    ck = tiny_checkpoints()
    return load_pairwise(ck["pairwise"]), load_monocular(ck["monocular"])


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    write_dataset(root, scenes=2, views=3, kind="object", size=(48, 64), progress=False)
    return root


def _images(net, b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    h, w = net.cfg.img_size
    return torch.rand(b, 3, h, w, generator=g) * 2 - 1, torch.rand(b, 3, h, w, generator=g) * 2 - 1


def test_fusion_blocks_are_the_papers_for_twelve_blocks():
    assert fusion_blocks(12) == [0, 4, 8, 11]
    assert fusion_blocks(4) == [0, 1, 2, 3]


@pytest.mark.parametrize("fusion", FUSIONS)
def test_a_variant_starts_as_its_pairwise_network_and_then_uses_the_cues(branches, fusion):
    pairwise, monocular = branches
    net = MonoFusionNet.from_pairwise(pairwise, monocular, fusion).eval()
    i1, i2 = _images(pairwise)
    with torch.no_grad():
        ref, out = pairwise(i1, i2), net(i1, i2)
        assert torch.allclose(out.pts1, ref.pts1, atol=1e-6) and torch.allclose(out.conf2, ref.conf2, atol=1e-6)
        # once the new weights move, the monocular input changes the prediction
        new = net.patch_embed.proj.weight[:, 3:] if fusion == "input" else net.fuse1[0].proj.weight
        new.normal_(std=0.1)
        moved = net(i1, i2)
    assert (moved.pts1 - ref.pts1).abs().max() > 1e-3
    assert pairwise.patch_embed.proj.weight.shape[1] == 3  # the source network is left as it was


@pytest.mark.parametrize("fusion", FUSIONS)
def test_a_variant_trains_what_the_paper_trains(branches, data, tmp_path, fusion):
    pairwise, monocular = branches
    task = FusionTask(StageSpec("mono3r", fusion=fusion), pairwise, monocular)
    trainable = {n for n, p in task.model.named_parameters() if p.requires_grad}
    tops = {n.split(".")[0] for n in trainable}
    encoder = {"patch_embed", "enc_blocks", "enc_norm"}
    assert not any(n.startswith("monocular.") for n in trainable)
    assert {"dec_blocks", "dec_blocks2", "downstream_head1", "downstream_head2"} <= tops
    if fusion == "input":  # everything of the pairwise network, the encoder included
        assert encoder <= tops
    else:  # the encoder frozen, the fusion modules trained
        assert not encoder & tops and {"fuse1", "fuse2"} <= tops
    before = {n: p.detach().clone() for n, p in task.model.named_parameters()}
    cfg = TrainConfig(out=str(tmp_path), steps=2, batch_size=2, lr=1e-3, warmup=1, save_every=100, log_every=1)
    res = train(task, PairDataset(data, resolution=(32, 32), seed=0), cfg, resume=False, progress=False)
    assert all(torch.isfinite(torch.tensor(r["loss"])) for r in res["history"])
    after = dict(task.model.named_parameters())
    for n in before:
        if n not in trainable:
            assert torch.equal(before[n], after[n]), f"frozen {n} changed"
    changed = [n for n in trainable if not torch.equal(before[n], after[n])]
    assert any(n.startswith("fuse" if fusion == "decoder" else "patch_embed") for n in changed)
    # the exported model is our format, kind mono-fusion, and loads as the same network
    loaded = load_fusion(tmp_path / "model.safetensors")
    assert isinstance(load_model(tmp_path / "model.safetensors"), MonoFusionNet)
    assert "Variant" in inspect_checkpoint(tmp_path / "model.safetensors").kind
    i1, i2 = _images(pairwise, seed=1)
    task.model.eval()
    with torch.no_grad():
        a, b = task.model(i1, i2), loaded(i1, i2)
    assert torch.equal(a.pts1, b.pts1) and torch.equal(a.conf2, b.conf2)


@pytest.mark.parametrize("fusion", FUSIONS)
def test_the_multiview_pipeline_runs_a_variant_as_it_runs_dust3r(branches, fusion):
    pairwise, monocular = branches
    net = MonoFusionNet.from_pairwise(pairwise, monocular, fusion).eval()
    with torch.no_grad():
        for p in (net.patch_embed.proj.weight[:, 3:],) if fusion == "input" else (*net.fuse1.parameters(),):
            p.normal_(std=0.1)
    i1, i2 = _images(pairwise, b=2, seed=2)
    images = torch.cat([i1, i2])  # 4 views
    pred = run_pairs(net, images, [(0, 1), (3, 2)], batch_size=3, progress=False)
    with torch.no_grad():
        ref = net(images[[0, 3]], images[[1, 2]])
    assert torch.allclose(pred.pts1, ref.pts1, atol=1e-5) and torch.allclose(pred.pts2, ref.pts2, atol=1e-5)


def test_mono_input_channels_are_scale_free_and_zero_where_invalid():
    g = torch.Generator().manual_seed(3)
    pts = torch.rand(2, 8, 8, 3, generator=g) + torch.tensor([0.0, 0.0, 1.0])
    valid = torch.rand(2, 8, 8, generator=g) > 0.3
    pts = pts * valid[..., None]
    a, b = mono_input_channels(pts, valid), mono_input_channels(pts * 7.5, valid)
    assert a.shape == (2, 3, 8, 8) and torch.allclose(a, b, atol=1e-6)
    assert (a.permute(0, 2, 3, 1)[~valid] == 0).all()
    z = a[:, 2].flatten(1)
    med = torch.stack([z[i][valid[i].flatten()].median() for i in range(2)])
    assert torch.allclose(med, torch.ones(2), atol=1e-6)


def test_pooled_tokens_follow_the_encoders_order_for_portrait_images():
    g = torch.Generator().manual_seed(4)
    f = torch.rand(3, 5, 32, 48, generator=g)
    tr = torch.tensor([False, True, False])
    tok = pooled_tokens(f, 16, tr)
    assert torch.equal(tok[~tr], pooled_tokens(f[~tr], 16, None))
    assert torch.allclose(tok[tr], pooled_tokens(f[tr].transpose(-1, -2), 16, None), atol=1e-6)


def test_cli_trains_a_variant_and_refuses_fusion_outside_the_mono3r_stage(data, tmp_path):
    ck = tiny_checkpoints()
    base = [sys.executable, "-m", "mono3r.cli", "train", "--data", str(data), "--size", "32", "--quiet"]
    base += ["--steps", "1", "--batch-size", "2", "--warmup", "1"]
    out = tmp_path / "v2"
    run = subprocess.run(
        base
        + ["--stage", "mono3r", "--fusion", "decoder", "--pairwise", str(ck["pairwise"])]
        + ["--monocular", str(ck["monocular"]), "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=REPO_ROOT,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert load_fusion(out / "model.safetensors").fusion == "decoder"
    bad = subprocess.run(
        base + ["--stage", "pairwise", "--fusion", "input", "--out", str(tmp_path / "bad")],
        capture_output=True,
        text=True,
        cwd=REPO_ROOT,
    )
    assert bad.returncode != 0 and "--fusion applies to --stage mono3r only" in bad.stderr


def test_reconstruct_loads_a_variant_file_by_path_and_names_it(branches, tmp_path):
    import numpy as np
    import PIL.Image

    from mono3r.checkpoints.mono3r import save_fusion
    from mono3r.multiview.reconstruct import reconstruct

    pairwise, monocular = branches
    net = MonoFusionNet.from_pairwise(pairwise, monocular, "decoder")
    path = save_fusion(net, tmp_path / "v2.safetensors")
    yy, xx = np.mgrid[0:64, 0:64]
    for k in range(3):
        img = np.stack([np.sin(xx / 9 + k) * 120 + 128, np.cos(yy / 7 - k) * 120 + 128, (xx + yy + 10 * k) % 255], -1)
        PIL.Image.fromarray(img.astype(np.uint8)).save(tmp_path / f"im{k}.png")
    scene = reconstruct(sorted(tmp_path.glob("im*.png")), checkpoint=path, size=64, iters=2, progress=False)
    assert scene.info["model"].startswith("ablation variant") and len(scene.names) == 3
    assert np.isfinite(scene.pts3d).all()
