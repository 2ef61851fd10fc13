"""The training loop: the paper's freezing, a decreasing loss, checkpoints, resume, torchrun DDP."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch
from conftest import REPO_ROOT, tiny_checkpoint_args, tiny_checkpoints

from mono3r.data import PairDataset, write_dataset
from mono3r.models import Mono3R
from mono3r.train import TrainConfig, train


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    write_dataset(root, scenes=2, views=3, kind="object", size=(48, 64), progress=False)
    return root


def _model():
    return Mono3R.from_checkpoints(**tiny_checkpoints())


def test_train_decreases_loss_freezes_and_resumes(data, tmp_path):
    model = _model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    ds = PairDataset(data, resolution=(32, 32), jitter=False)
    cfg = TrainConfig(out=str(tmp_path), steps=8, batch_size=2, lr=1e-3, save_every=4)
    res = train(model, ds, cfg, resume=False, progress=False)
    losses = [h["loss"] for h in res["history"]]
    assert len(losses) == 8 and sum(losses[-3:]) / 3 < sum(losses[:3]) / 3
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before if k.startswith("monocular."))
    assert torch.equal(before["pairwise.enc_blocks.0.attn.qkv.weight"], after["pairwise.enc_blocks.0.attn.qkv.weight"])
    assert torch.equal(before["pairwise.dec_blocks.7.mlp.fc1.weight"], after["pairwise.dec_blocks.7.mlp.fc1.weight"])
    assert not torch.equal(
        before["pairwise.dec_blocks.9.mlp.fc1.weight"], after["pairwise.dec_blocks.9.mlp.fc1.weight"]
    )
    assert not torch.equal(before["refiner.delta_head.2.weight"], after["refiner.delta_head.2.weight"])
    assert (tmp_path / "last.safetensors").is_file() and (tmp_path / "train_state.pt").is_file()
    # resume: a fresh model continues from step 8
    resumed = _model()
    res2 = train(resumed, ds, TrainConfig(out=str(tmp_path), steps=10, batch_size=2, lr=1e-3), progress=False)
    assert [h["step"] for h in res2["history"]] == list(range(1, 11))
    assert res2["history"][:8] == res["history"]
    reloaded = Mono3R.load(tmp_path / "last.safetensors")
    assert torch.equal(reloaded.refiner.delta_head[2].weight, resumed.refiner.delta_head[2].weight)
    assert not torch.equal(reloaded.refiner.delta_head[2].weight, after["refiner.delta_head.2.weight"])


def test_torchrun_two_processes(data, tmp_path):
    out = tmp_path / "ddp"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "mono3r.cli",
        "train",
        "--data",
        str(data),
        *tiny_checkpoint_args(),
        "--out",
        str(out),
        "--steps",
        "2",
        "--batch-size",
        "1",
        "--size",
        "32",
        "--quiet",
        "--no-resume",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (out / "last.safetensors").is_file()
    assert [h["step"] for h in json.loads((out / "history.json").read_text())] == [1, 2]
