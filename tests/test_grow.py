"""Growing the monocular backbone: the grown network computes what the trained one did, its new
blocks learn from the first step, and a grown run's state rebuilds and resumes."""

from __future__ import annotations

import pytest
import torch
from conftest import tiny_checkpoints

from mono3r.checkpoints import load_monocular
from mono3r.data import PairDataset, write_dataset
from mono3r.train import MonocularTask, StageSpec, TrainConfig, train
from mono3r.train.grow import deepen_monocular, new_blocks_after
from mono3r.train.stages import stage_weights
from mono3r.train.state import state_model_config


def _tiny():
    return load_monocular(tiny_checkpoints()["monocular"]).eval()


def test_new_blocks_after_spreads_the_new_blocks_latest_first():
    assert new_blocks_after(6, 6) == [0] * 6
    assert new_blocks_after(6, 10) == [0, 0, 1, 1, 1, 1]
    assert new_blocks_after(6, 12) == [1] * 6
    assert new_blocks_after(5, 13) == [1, 1, 2, 2, 2]
    assert all(sum(new_blocks_after(d, n)) == n - d for d in (1, 4, 6) for n in range(d, 3 * d + 2))


@pytest.mark.parametrize("extra", [1, 3, 5, 7])
def test_deepened_network_computes_the_same_output(extra):
    model = _tiny()
    depth = len(model.backbone.blocks)
    grown = deepen_monocular(model, depth + extra).eval()
    assert len(grown.backbone.blocks) == depth + extra
    # the trained blocks keep their weights, in order; the head reads the same ones as before
    old, new = model.state_dict(), grown.state_dict()
    assert all(torch.equal(v, new[k]) for k, v in old.items() if not k.startswith("backbone.blocks."))
    x = torch.rand(2, 3, 56, 70, generator=torch.Generator().manual_seed(extra))
    with torch.no_grad():
        a, b = model(x, 20), grown(x, 20)
    assert torch.allclose(a.points, b.points, atol=1e-6, rtol=0) and torch.equal(a.mask > 0.5, b.mask > 0.5)
    assert torch.allclose(a.feature, b.feature, atol=1e-6, rtol=0)
    # ...and a network grown from random weights is not the trained one (the check can fail)
    other = deepen_monocular(load_monocular(tiny_checkpoints()["monocular"]), depth + extra).eval()
    with torch.no_grad():
        other.backbone.blocks[0].attn.qkv.weight.mul_(1.5)
        assert not torch.allclose(other(x, 20).points, a.points, atol=1e-4)


def test_new_blocks_get_gradients_at_the_first_step():
    model = _tiny()
    depth = len(model.backbone.blocks)
    grown = deepen_monocular(model, depth + 2)
    taken = set(grown.config["intermediate_layers"])
    out = grown(torch.rand(1, 3, 42, 42), 9)
    out.points.square().mean().backward()
    new_blocks = [i for i in range(depth + 2) if grown.backbone.blocks[i].attn.proj.weight.abs().sum() == 0]
    assert len(new_blocks) == 2 and not taken.isdisjoint(new_blocks)
    for i in new_blocks:
        blk = grown.backbone.blocks[i]
        assert blk.attn.proj.weight.grad.abs().sum() > 0 and blk.mlp.fc2.weight.grad.abs().sum() > 0


def test_deepen_refuses_to_shrink_and_keeps_an_equal_depth():
    model = _tiny()
    depth = len(model.backbone.blocks)
    assert deepen_monocular(model, depth) is model
    with pytest.raises(ValueError, match="can only grow"):
        deepen_monocular(model, depth - 1)


def test_grown_run_records_its_architecture_and_resumes(tmp_path):
    root = tmp_path / "data"
    write_dataset(root, scenes=2, views=2, kind="object", size=(48, 64), progress=False)
    depth = len(_tiny().backbone.blocks) + 2

    def run(steps):
        task = MonocularTask(StageSpec("monocular", backbone_depth=depth), _tiny())
        cfg = TrainConfig(out=str(tmp_path / "run"), steps=steps, batch_size=2, lr=1e-3, warmup=1, log_every=1)
        res = train(task, PairDataset(root, resolution=(28, 28), seed=0), cfg, progress=False)
        return task, res

    task, _ = run(2)
    state = tmp_path / "run" / "state.safetensors"
    assert state_model_config(state)["encoder_dims"]["depth"] == depth
    rebuilt = stage_weights(state, "monocular")
    assert len(rebuilt.backbone.blocks) == depth
    assert all(torch.equal(v, rebuilt.state_dict()[k]) for k, v in task.model.state_dict().items())
    _, res = run(3)  # the same command again continues the grown run
    assert res["steps"] == 3 and [h["step"] for h in res["history"]] == [1, 2, 3]
    # an ungrown run records its own architecture too (here not the mini one)
    plain = MonocularTask(StageSpec("monocular"), _tiny())
    cfg = TrainConfig(out=str(tmp_path / "p"), steps=1, batch_size=2)
    train(plain, PairDataset(root, resolution=(28, 28), seed=0), cfg, progress=False)
    assert len(stage_weights(tmp_path / "p" / "state.safetensors", "monocular").backbone.blocks) == depth - 2


def test_states_without_a_recorded_architecture_read_as_the_mini_one():
    from conftest import REPO_ROOT

    state = REPO_ROOT / "runs" / "monocular_47k_scenes" / "state.safetensors"
    assert state_model_config(state) is None  # written before architectures were recorded
    assert len(stage_weights(state, "monocular").backbone.blocks) == 6


def test_new_blocks_alone_get_the_fresh_learning_rate(tmp_path, capsys):
    from mono3r.cli import main
    from mono3r.train.grow import new_block_indices
    from mono3r.train.stages import param_groups

    depth = len(_tiny().backbone.blocks)
    task = MonocularTask(StageSpec("monocular", backbone_depth=depth + 3), _tiny())
    assert task.new_blocks == new_block_indices(depth, depth + 3)
    assert all(task.model.backbone.blocks[i].attn.proj.weight.abs().sum() == 0 for i in task.new_blocks)
    groups = param_groups(task.model, 0.05, 10.0, task.fresh_prefixes())
    fresh = {id(p) for g in groups if g["lr_mult"] == 10.0 for p in g["params"]}
    names = {n for n, p in task.model.named_parameters() if id(p) in fresh}
    assert names and all(n.split(".")[2] in {str(i) for i in task.new_blocks} for n in names)
    assert len(names) == 14 * 3  # every tensor of the three new blocks, none of the trained ones
    assert MonocularTask(StageSpec("monocular"), _tiny()).fresh_prefixes() == ()
    args = ["train", "--stage", "monocular", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--steps", "1"]
    assert main(args + ["--new-blocks-lr-mult", "10"]) == 2
    assert "--new-blocks-lr-mult applies to --stage monocular with --backbone-depth" in capsys.readouterr().err
