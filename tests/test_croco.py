"""Cross-view completion (CroCo) pretraining: the network, its loss, the ``croco`` stage and the
hand-over of its encoder and decoder to a pairwise run."""

from __future__ import annotations

import pytest
import torch
from conftest import TINY_PAIRWISE

from mono3r.checkpoints import load_pairwise
from mono3r.checkpoints.croco import load_croco, pairwise_from_croco, save_croco
from mono3r.checkpoints.errors import CheckpointError
from mono3r.data import PairDataset, write_dataset
from mono3r.models.croco import CroCoNet, patchify, random_masks
from mono3r.models.pairwise import PairwiseConfig
from mono3r.train import CroCoTask, StageSpec, TrainConfig, train
from mono3r.train.losses import completion_loss
from mono3r.train.stages import stage_weights

TINY = PairwiseConfig(**TINY_PAIRWISE)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("croco_data")
    write_dataset(root, scenes=2, views=3, kind="object", size=(48, 64), progress=False)
    return root


def _net(seed=0) -> CroCoNet:
    torch.manual_seed(seed)
    return CroCoNet(TINY).eval()


def test_patchify_lays_out_patches_row_major_pixels_then_channels():
    img = torch.arange(2 * 3 * 4 * 6, dtype=torch.float32).reshape(2, 3, 4, 6)
    p = patchify(img, 2)
    assert p.shape == (2, 6, 12)
    # patch (row 1, col 2) -> index 5; its pixel (0, 1), channel 2 -> (0 * 2 + 1) * 3 + 2
    assert p[1, 5, 5] == img[1, 2, 2, 5]
    assert p[0, 0, :3].tolist() == img[0, :, 0, 0].tolist()


def test_random_masks_hide_the_ratio_and_never_all_or_nothing():
    g = torch.Generator().manual_seed(0)
    m = random_masks(5, 196, 0.9, g)
    assert m.dtype == torch.bool and (m.sum(1) == 176).all()
    assert not torch.equal(m[0], m[1])  # each row draws its own
    assert (random_masks(3, 4, 0.99, g).sum(1) == 3).all()  # one patch stays visible
    assert (random_masks(3, 4, 0.01, g).sum(1) == 1).all()  # one patch is hidden


def test_completion_loss_scores_hidden_patches_only_and_each_patch_in_its_own_scale():
    g = torch.Generator().manual_seed(1)
    pred, target = torch.randn(2, 6, 12, generator=g), torch.randn(2, 6, 12, generator=g)
    masks = torch.tensor([[1, 0, 1, 0, 0, 1], [0, 1, 1, 0, 1, 0]], dtype=torch.bool)
    loss = completion_loss(pred, target, masks)
    visible_changed = torch.where(masks[..., None], pred, pred + 5)
    assert torch.allclose(completion_loss(visible_changed, target, masks), loss)
    # a patch's target brightened and contrasted: the same normalised target
    scaled = target * torch.linspace(0.5, 3, 6)[None, :, None] + 7
    assert torch.allclose(completion_loss(pred, scaled, masks), loss, atol=1e-5)
    normalised = (target - target.mean(-1, keepdim=True)) / target.std(-1, keepdim=True)
    assert torch.allclose(completion_loss(normalised, target, masks), torch.tensor(0.0), atol=1e-5)
    assert completion_loss(pred, target, masks) > 0.5


def test_prediction_never_sees_the_hidden_pixels_but_reads_the_other_view():
    net = _net()
    g = torch.Generator().manual_seed(2)
    img1, img2 = torch.rand(2, 3, 32, 32, generator=g) * 2 - 1, torch.rand(2, 3, 32, 32, generator=g) * 2 - 1
    masks = random_masks(2, 16, 0.75, g)
    with torch.no_grad():
        pred = net(img1, img2, masks)
        hidden = masks.view(2, 4, 4).repeat_interleave(8, 1).repeat_interleave(8, 2)[:, None]
        repainted = torch.where(hidden, torch.rand_like(img1), img1)
        assert torch.allclose(net(repainted, img2, masks), pred, atol=1e-6)
        assert not torch.allclose(net(img1, img2.flip(-1), masks), pred, atol=1e-3)
    assert pred.shape == (2, 16, 8 * 8 * 3)
    with pytest.raises(ValueError, match="same number of patches"):
        net(img1, img2, torch.stack([masks[0], ~masks[0]]))
    with pytest.raises(ValueError, match=r"expected \(2, 16\)"):
        net(img1, img2, masks[:, :8])


def test_pairwise_from_croco_hands_over_encoder_and_both_decoders():
    croco = _net(3)
    net = pairwise_from_croco(croco).eval()
    for name in ("patch_embed", "enc_blocks", "enc_norm", "decoder_embed", "dec_blocks", "dec_norm"):
        a, b = getattr(croco, name).state_dict(), getattr(net, name).state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a), name
    a, b = net.dec_blocks.state_dict(), net.dec_blocks2.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert torch.equal(net.mask_token, croco.mask_token)
    img = torch.rand(1, 3, 32, 32)
    with torch.no_grad():  # the same encoder: all of an image's tokens through CroCo's blocks
        x, pos = croco.patch_embed(img, None)
        from mono3r.models.pairwise import encode_tokens

        assert torch.allclose(net.encode(img).tokens, encode_tokens(croco.enc_blocks, croco.enc_norm, x, pos, TINY))


def _cfg(out, steps):
    return TrainConfig(out=str(out), steps=steps, batch_size=2, lr=1e-3, warmup=1, save_every=100, log_every=1)


def test_croco_stage_learns_resumes_exactly_and_starts_a_pairwise_run(data, tmp_path):
    pairs = PairDataset(data, resolution=(32, 32), seed=0)

    def task():
        return CroCoTask(StageSpec("croco", mask_ratio=0.75), _net(4).train())

    straight = train(task(), pairs, _cfg(tmp_path / "a", 4), resume=False, progress=False)["history"]
    train(task(), pairs, _cfg(tmp_path / "b", 2), resume=False, progress=False)
    torch.manual_seed(77)  # the masks are the run's seed and step, not the caller's RNG
    resumed_task = task()
    resumed = train(resumed_task, pairs, _cfg(tmp_path / "b", 4), progress=False)["history"]
    assert [h["loss"] for h in resumed] == [h["loss"] for h in straight]
    assert all("completion" in h for h in straight)
    croco = load_croco(tmp_path / "b" / "model.safetensors")
    trained = resumed_task.model.state_dict()
    assert all(torch.equal(v, trained[k]) for k, v in croco.state_dict().items())
    # a pairwise run starts from the file or from the run's state: the same encoder either way
    for src in ("model.safetensors", "state.safetensors"):
        net = stage_weights(tmp_path / "b" / src, "pairwise")
        assert torch.equal(net.enc_blocks[1].mlp.fc2.weight, trained["enc_blocks.1.mlp.fc2.weight"])
        assert torch.equal(net.dec_blocks2[0].cross_attn.proj.weight, trained["dec_blocks.0.cross_attn.proj.weight"])
    with pytest.raises(CheckpointError, match=r"croco\) network: pretraining, without pointmap heads"):
        load_pairwise(tmp_path / "b" / "model.safetensors")
    with pytest.raises(ValueError, match="mask_ratio"):
        CroCoTask(StageSpec("croco", mask_ratio=1.0), _net())
    assert "mask_ratio" not in StageSpec("pairwise").to_dict()  # older states resume


def test_cli_croco_stage_and_its_flags(data, tmp_path, capsys):
    from mono3r.cli import main

    base = ["train", "--data", str(data), "--steps", "1", "--batch-size", "2", "--size", "32", "--quiet"]
    assert main(base + ["--stage", "croco", "--out", str(tmp_path / "c")]) == 0
    assert load_croco(tmp_path / "c" / "model.safetensors").cfg.enc_embed_dim == 192  # the mini network's
    out = tmp_path / "p"
    assert (
        main(base + ["--stage", "pairwise", "--init", str(tmp_path / "c" / "model.safetensors"), "--out", str(out)])
        == 0
    )
    assert load_pairwise(out / "model.safetensors").cfg.dec_depth == 4
    capsys.readouterr()
    assert main(base + ["--stage", "pairwise", "--mask-ratio", "0.5", "--out", str(tmp_path / "x")]) == 2
    assert "--mask-ratio applies to --stage croco only" in capsys.readouterr().err
    assert main(base + ["--stage", "croco", "--train-decoder-blocks", "1", "--out", str(tmp_path / "y")]) == 2
    assert "trains its whole network" in capsys.readouterr().err
    with pytest.raises(SystemExit) as refused:
        main(base + ["--stage", "croco", "--mask-ratio", "1", "--out", str(tmp_path / "z")])
    assert refused.value.code == 2 and "strictly between 0 and 1" in capsys.readouterr().err


def test_croco_file_round_trip(tmp_path):
    net = _net(5)
    save_croco(net, tmp_path / "c.safetensors")
    back = load_croco(tmp_path / "c.safetensors")
    assert all(torch.equal(v, back.state_dict()[k]) for k, v in net.state_dict().items())
    from mono3r.checkpoints import inspect_checkpoint, save_pairwise

    info = inspect_checkpoint(tmp_path / "c.safetensors")
    assert info.kind == "cross-view completion (CroCo)" and info.num_parameters == net.num_parameters()

    save_pairwise(pairwise_from_croco(net), tmp_path / "p.safetensors")
    with pytest.raises(CheckpointError, match="not a cross-view completion"):
        load_croco(tmp_path / "p.safetensors")
