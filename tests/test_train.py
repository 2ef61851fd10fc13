"""Training: the three stages, exact resume, one atomic state file, freezing, schedule, data mix,
the MoGe objective, and torchrun DDP."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import safetensors
import torch
from conftest import REPO_ROOT, parity_file, tiny_checkpoints

from mono3r.checkpoints import load_monocular, load_pairwise
from mono3r.checkpoints.errors import CheckpointError
from mono3r.data import DatasetMix, PairDataset, write_dataset
from mono3r.train import (
    MINI_MONOCULAR,
    MINI_PAIRWISE,
    Mono3RTask,
    MonocularTask,
    PairwiseTask,
    StageSpec,
    TrainConfig,
    moge_loss,
    train,
)
from mono3r.train.loop import lr_factor
from mono3r.train.losses import fit_scale_zshift, local_points_loss


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    write_dataset(root, scenes=2, views=3, kind="object", size=(48, 64), progress=False)
    return root


def _pairs(data, seed=0):
    return PairDataset(data, resolution=(32, 32), seed=seed)


def _pairwise_task(**kw):
    return PairwiseTask(StageSpec("pairwise", **kw), load_pairwise(tiny_checkpoints()["pairwise"]))


def _mono3r_task(**kw):
    ck = tiny_checkpoints()
    return Mono3RTask(StageSpec("mono3r", **kw), load_pairwise(ck["pairwise"]), load_monocular(ck["monocular"]))


def _cfg(out, steps, **kw):
    base = dict(batch_size=2, lr=1e-3, warmup=2, save_every=100, log_every=1)
    return TrainConfig(out=str(out), steps=steps, **(base | kw))


def _weights(model):
    return {k: v.clone() for k, v in model.state_dict().items()}


@pytest.mark.parametrize("make", [_pairwise_task, _mono3r_task], ids=["pairwise", "mono3r"])
def test_resume_matches_an_uninterrupted_run(data, tmp_path, make):
    """4 steps straight == 2 steps, a fresh process state (new model object), resume to 4."""
    torch.manual_seed(0)
    a = make()
    ra = train(a, _pairs(data), _cfg(tmp_path / "a", 4), resume=False, progress=False)
    torch.manual_seed(0)
    b = make()
    train(b, _pairs(data), _cfg(tmp_path / "b", 2), resume=False, progress=False)
    torch.manual_seed(123)  # the resumed run must not depend on the caller's RNG
    c = make()
    rc = train(c, _pairs(data), _cfg(tmp_path / "b", 4), progress=False)
    wa, wc = a.model.state_dict(), c.model.state_dict()
    assert all(torch.equal(wa[k], wc[k]) for k in wa), [k for k in wa if not torch.equal(wa[k], wc[k])][:5]
    assert [h["loss"] for h in rc["history"]] == [h["loss"] for h in ra["history"]]
    logged = [json.loads(line)["step"] for line in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert logged == [1, 2, 3, 4]
    # a resume that drops the optimizer state diverges: the test above would see it
    d = make()
    train(d, _pairs(data), _cfg(tmp_path / "d", 2), resume=False, progress=False)
    (tmp_path / "d" / "state.safetensors").unlink()
    d2 = make()
    d2.model.load_state_dict(d.model.state_dict())
    train(d2, _pairs(data), _cfg(tmp_path / "d", 4), progress=False)
    wd = d2.model.state_dict()
    assert not all(torch.equal(wa[k], wd[k]) for k in wa)


def test_fixed_seed_gives_identical_losses(data, tmp_path):
    runs = []
    for k in range(2):
        torch.manual_seed(0)
        r = train(_pairwise_task(), _pairs(data), _cfg(tmp_path / f"r{k}", 3), resume=False, progress=False)
        runs.append([h["loss"] for h in r["history"]])
    assert runs[0] == runs[1]


def test_state_is_one_atomic_file(data, tmp_path, monkeypatch):
    out = tmp_path / "run"
    task = _pairwise_task()
    train(task, _pairs(data), _cfg(out, 2, save_every=1), resume=False, progress=False)
    state = out / "state.safetensors"
    with safetensors.safe_open(str(state), "pt") as f:
        keys = set(f.keys())
        header = json.loads(f.metadata()["mono3r_train"])
    assert header["step"] == 2 and "rng.torch" in keys
    assert any(k.startswith("model.") for k in keys) and any(k.endswith(".exp_avg_sq") for k in keys)
    before = state.read_bytes()
    # a kill while the next state is written leaves the previous one whole, and no temp file
    import mono3r.train.state as st

    def dying(tensors, path, metadata=None):
        open(path, "wb").write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(st, "save_file", dying)
    with pytest.raises(KeyboardInterrupt):
        train(_pairwise_task(), _pairs(data), _cfg(out, 3, save_every=1), progress=False)
    assert state.read_bytes() == before
    assert not list(out.glob(".*tmp"))


def test_resume_refuses_other_settings(data, tmp_path):
    train(_pairwise_task(), _pairs(data), _cfg(tmp_path, 1), resume=False, progress=False)
    with pytest.raises(ValueError, match="other settings"):
        train(_pairwise_task(train_decoder_blocks=1), _pairs(data), _cfg(tmp_path, 2), progress=False)


def _trainable(model):
    return {n for n, p in model.named_parameters() if p.requires_grad}


@pytest.mark.parametrize(
    "kw, blocks, heads",
    [
        (dict(trainable="paper"), 2, True),
        (dict(trainable="paper", train_decoder_blocks=1), 1, True),
        (dict(trainable="paper", train_decoder_blocks=0), 0, True),
        (dict(trainable="heads-refiner"), 0, True),
        (dict(trainable="refiner"), 0, False),
    ],
)
def test_mono3r_stage_trains_exactly_its_parameters(kw, blocks, heads):
    task = _mono3r_task(**kw)
    model = task.model
    n = len(model.pairwise.dec_blocks)
    expected = set()
    for name, _ in model.named_parameters():
        part = name.split(".")
        if part[0] == "refiner":
            expected.add(name)
        elif part[0] == "pairwise":
            if part[1] in ("dec_blocks", "dec_blocks2") and int(part[2]) >= n - blocks:
                expected.add(name)
            elif part[1] == "dec_norm" and blocks > 0:
                expected.add(name)
            elif part[1].startswith("downstream_head") and heads and "refinenet4.resConfUnit1" not in name:
                expected.add(name)
    assert _trainable(model) == expected


def test_mono3r_stage_updates_only_trainable_parameters(data, tmp_path):
    task = _mono3r_task(train_decoder_blocks=1)
    before = {n: p.detach().clone() for n, p in task.model.named_parameters()}
    train(task, _pairs(data), _cfg(tmp_path, 2), resume=False, progress=False)
    after = dict(task.model.named_parameters())
    trainable = _trainable(task.model)
    for k in before:
        if k in trainable:
            assert not torch.equal(before[k], after[k]) or k.endswith("refinenet4.resConfUnit1.conv1.bias"), k
        else:
            assert torch.equal(before[k], after[k]), f"frozen {k} changed"


def test_refiner_lr_mult_scales_only_the_refiner(data, tmp_path):
    from mono3r.train.stages import param_groups

    task = _mono3r_task(train_decoder_blocks=1)
    plain = param_groups(task.model, 0.05)
    assert len(plain) == 2 and all(g["lr_mult"] == 1.0 for g in plain)
    groups = param_groups(task.model, 0.05, fresh_lr_mult=10.0)
    ids = {id(p): n for n, p in task.model.named_parameters()}
    for g in groups:
        names = [ids[id(p)] for p in g["params"]]
        assert all(n.startswith("refiner.") == (g["lr_mult"] == 10.0) for n in names)
    assert sum(len(g["params"]) for g in groups) == sum(len(g["params"]) for g in plain)
    res = train(task, _pairs(data), _cfg(tmp_path, 2, fresh_lr_mult=10.0), resume=False, progress=False)
    rec = res["history"][-1]
    # the refinement diagnostics: P^0's unweighted error beside each iterate's
    assert {"reg_0", "reg_1", "reg_2"} <= set(rec) and all(np.isfinite(rec[k]) for k in ("reg_0", "reg_2"))
    state = safetensors.safe_open(str(tmp_path / "state.safetensors"), "pt").metadata()
    header = json.loads(state["mono3r_train"])
    assert sorted(g["lr_mult"] for g in header["param_groups"]) == [1.0, 1.0, 10.0, 10.0]
    hg = header["param_groups"]
    assert [g["lr"] for g in hg] == pytest.approx([g["lr_mult"] * rec["lr"] for g in hg])


def test_pairwise_stage_from_scratch_and_fine_tune():
    scratch = PairwiseTask(StageSpec("pairwise"))
    assert scratch.model.cfg == MINI_PAIRWISE
    assert all(p.requires_grad for n, p in scratch.model.named_parameters() if "refinenet4.resConfUnit1" not in n)
    tuned = _pairwise_task(train_decoder_blocks=0)
    names = _trainable(tuned.model)
    assert names and all(n.startswith("downstream_head") for n in names)
    with pytest.raises(ValueError, match="train_decoder_blocks"):
        _pairwise_task(train_decoder_blocks=99)


def test_monocular_stage_learns(data, tmp_path):
    task = MonocularTask(StageSpec("monocular"), load_monocular(tiny_checkpoints()["monocular"]))
    cfg = TrainConfig(out=str(tmp_path), steps=12, batch_size=2, lr=3e-3, warmup=1, log_every=1)
    res = train(task, _pairs(data), cfg, resume=False, progress=False)
    losses = [h["loss"] for h in res["history"]]
    assert np.mean(losses[-3:]) < np.mean(losses[:3])
    assert load_monocular(tmp_path / "model.safetensors").version == 1


def test_monocular_stage_with_local_loss_logs_it(data, tmp_path, capsys):
    from mono3r.cli import main

    task = MonocularTask(StageSpec("monocular", local_weight=0.5), load_monocular(tiny_checkpoints()["monocular"]))
    cfg = TrainConfig(out=str(tmp_path), steps=2, batch_size=2, lr=1e-3, warmup=1, log_every=1)
    res = train(task, _pairs(data), cfg, resume=False, progress=False)
    assert all(h["local"] > 0 for h in res["history"])
    assert StageSpec("monocular").to_dict() == StageSpec("monocular", local_weight=0.0).to_dict()  # old states resume
    args = ["train", "--data", str(data), "--out", str(tmp_path / "r"), "--steps", "1", "--local-loss-weight", "1"]
    assert main(args + ["--stage", "pairwise"]) == 2
    assert "--local-loss-weight applies to --stage monocular only" in capsys.readouterr().err


def test_monocular_stage_with_varying_tokens_draws_them_and_resumes(data, tmp_path, capsys):
    """``num_tokens = [lo, hi]``: every step's count lies in the range, is logged, is not always the
    same, and a run resumed at step 2 draws the same counts (and losses) as one run straight."""
    from mono3r.cli import main

    def task():
        return MonocularTask(
            StageSpec("monocular", num_tokens=[4, 12]), load_monocular(tiny_checkpoints()["monocular"])
        )

    straight = train(task(), _pairs(data), _cfg(tmp_path / "a", 6), resume=False, progress=False)["history"]
    tokens = [h["tokens"] for h in straight]
    assert all(4 <= t <= 12 for t in tokens) and len(set(tokens)) > 1, tokens
    train(task(), _pairs(data), _cfg(tmp_path / "b", 2), resume=False, progress=False)
    torch.manual_seed(99)  # the caller's RNG must not change what the resumed run draws
    resumed = train(task(), _pairs(data), _cfg(tmp_path / "b", 6), progress=False)["history"]
    assert [h["tokens"] for h in resumed] == tokens
    assert [h["loss"] for h in resumed] == [h["loss"] for h in straight]
    # the default (one token per 14 x 14 pixels) logs no count and leaves old states' spec as it was
    plain = MonocularTask(StageSpec("monocular"), load_monocular(tiny_checkpoints()["monocular"]))
    history = train(plain, _pairs(data), _cfg(tmp_path / "c", 1), resume=False, progress=False)["history"]
    assert "tokens" not in history[0]
    assert "num_tokens" not in plain.spec.to_dict()
    args = ["train", "--data", str(data), "--out", str(tmp_path / "r"), "--steps", "1"]
    assert main(args + ["--stage", "pairwise", "--num-tokens", "4", "8"]) == 2
    assert "--num-tokens applies to --stage monocular only" in capsys.readouterr().err
    assert main(args + ["--stage", "monocular", "--num-tokens", "8", "4"]) == 2
    assert "expected 1 <= LO <= HI" in capsys.readouterr().err
    with pytest.raises(SystemExit) as refused:
        main(args + ["--stage", "monocular", "--num-tokens", "0", "4"])
    assert refused.value.code == 2 and "--num-tokens: 0 is below the minimum 1" in capsys.readouterr().err


def test_monocular_mirror_matches_a_mirrored_camera(capsys, tmp_path, data):
    """``flip_prob``: a mirrored image's target is what a mirrored camera (``cx -> W - cx``, pixel
    centres at ``u + 0.5``) sees of the mirrored depth; the draws depend on the seed and step only."""
    from mono3r.cli import main
    from mono3r.geometry.pointmaps import depth_to_points

    g = torch.Generator().manual_seed(0)
    img, depth = torch.rand(6, 3, 8, 10, generator=g), 1 + torch.rand(6, 8, 10, generator=g)
    valid = torch.rand(6, 8, 10, generator=g) > 0.2
    K = torch.tensor([[9.0, 0, 4.2], [0, 9.0, 3.7], [0, 0, 1]]).expand(6, 3, 3)
    task = MonocularTask(StageSpec("monocular", flip_prob=1.0), load_monocular(tiny_checkpoints()["monocular"]))
    i2, g2, v2 = task.mirror(img, depth_to_points(depth, K), valid)
    K_mirrored = K.clone()
    K_mirrored[:, 0, 2] = 10 - K[:, 0, 2]
    assert torch.allclose(g2, depth_to_points(depth.flip(-1), K_mirrored), atol=1e-6)
    assert torch.equal(i2, img.flip(-1)) and torch.equal(v2, valid.flip(-1))
    half = MonocularTask(StageSpec("monocular", flip_prob=0.5), task.model)
    draws = []
    for step in range(4):
        half.step = step
        i3 = half.mirror(img, depth_to_points(depth, K), valid)[0]
        flipped = [torch.equal(i3[b], img[b].flip(-1)) for b in range(6)]
        assert all(f or torch.equal(i3[b], img[b]) for b, f in enumerate(flipped))
        assert torch.equal(half.mirror(img, depth_to_points(depth, K), valid)[0], i3)  # same step, same draw
        draws += flipped
    assert 0 < sum(draws) < len(draws)
    assert "flip_prob" not in StageSpec("monocular").to_dict()  # old states resume
    args = ["train", "--data", str(data), "--out", str(tmp_path / "r"), "--steps", "1"]
    assert main(args + ["--stage", "pairwise", "--flip-prob", "0.5"]) == 2
    assert "--flip-prob applies to --stage monocular only" in capsys.readouterr().err
    with pytest.raises(SystemExit) as refused:  # at parse time
        main(args + ["--stage", "monocular", "--flip-prob", "1.5"])
    assert refused.value.code == 2
    assert "--flip-prob: '1.5': expected a number in [0, 1]" in capsys.readouterr().err


def test_mini_configs_fit_the_size_budget():
    from mono3r.models import PairwiseNet
    from mono3r.models.monocular import MoGeV1

    n = PairwiseNet(MINI_PAIRWISE).num_parameters() + sum(p.numel() for p in MoGeV1(**MINI_MONOCULAR).parameters())
    assert n * 2 < 40e6  # fp16 bytes of the two branches, refiner aside


def test_fit_scale_zshift_is_robust_and_exact():
    g = torch.Generator().manual_seed(0)
    q = torch.rand(3, 500, 3, generator=g) + torch.tensor([0, 0, 1.0])
    p = (q - torch.tensor([0, 0, 0.4])) / 2.5
    p[:, :25] += 5 * torch.rand(3, 25, 3, generator=g)  # 5 % gross outliers
    s, t = fit_scale_zshift(p, q, torch.ones(3, 500, dtype=torch.bool))
    assert torch.allclose(s, torch.full((3,), 2.5), atol=1e-4) and torch.allclose(t, torch.full((3,), 0.4), atol=1e-4)


def test_fit_scale_zshift_never_mirrors():
    g = torch.Generator().manual_seed(2)
    q = torch.rand(2, 300, 3, generator=g) + torch.tensor([0, 0, 1.0])
    p = -q / 2  # a mirrored prediction: the unconstrained fit has s = -2
    p[..., 2] = 1 + 0.1 * torch.rand(2, 300, generator=g)
    s, _ = fit_scale_zshift(p, q, torch.ones(2, 300, dtype=torch.bool))
    assert (s > 0).all()


def test_moge_loss_zero_for_perfect_prediction_and_counts_mask_errors():
    g = torch.Generator().manual_seed(1)
    gt = torch.rand(2, 6, 6, 3, generator=g) + torch.tensor([0, 0, 2.0])
    valid = torch.rand(2, 6, 6, generator=g) > 0.3
    pred = gt * 0.5 - torch.tensor([0, 0, 0.3])  # affine: scale and z-shift only
    res = moge_loss(pred, valid.float(), gt, valid)
    assert res.points.item() < 1e-5 and res.mask.item() == 0.0
    # the points term gives no push along the free scale; the gauge term pulls it towards
    # mean log z = 0
    far = (pred * 20).requires_grad_(True)
    res = moge_loss(far, valid.float(), gt, valid)
    (g_points,) = torch.autograd.grad(res.points, far, retain_graph=True)
    assert (g_points * far).sum().abs().item() < 1e-4  # derivative along scaling
    (g_total,) = torch.autograd.grad(res.total, far)
    assert (g_total * far).sum().item() > 0.01  # descent shrinks the too-large scale
    wrong = moge_loss(pred, 1 - valid.float(), gt, valid)
    assert wrong.mask.item() == pytest.approx(1.0)
    shifted = pred.clone()
    shifted[..., 0] += 0.1  # an x shift is not an allowed affine freedom: it costs
    assert moge_loss(shifted, valid.float(), gt, valid).points.item() > 1e-3


def test_local_points_loss_sees_a_region_the_global_fit_hides():
    g = torch.Generator().manual_seed(3)
    gt = torch.rand(2, 32, 32, 3, generator=g) + torch.tensor([0, 0, 2.0])
    valid = torch.ones(2, 32, 32, dtype=torch.bool)  # cells of 8 x 8 and 4 x 4 pixels
    # every 4 x 4-grid cell its own scale and 3D shift: exact for both grids (an 8 x 8 cell lies
    # inside one 4 x 4 cell), far from one global affine fit
    s = 0.5 + torch.rand(2, 4, 1, 4, 1, 1, generator=g)
    t = torch.rand(2, 4, 1, 4, 1, 3, generator=g)
    per_cell = (gt.reshape(2, 4, 8, 4, 8, 3) * s + t).reshape(2, 32, 32, 3)
    assert local_points_loss(per_cell, gt, valid).item() < 1e-6
    assert moge_loss(per_cell, valid.float(), gt, valid).points.item() > 0.05
    # invariant to a global scale and 3D shift; a wrong shape inside a cell costs
    assert local_points_loss(3 * gt + torch.tensor([1.0, -2, 0.5]), gt, valid).item() < 1e-6
    bent = gt.clone()
    bent[:, :8, :8, 2] += torch.linspace(0, 1, 8)[None, :, None]
    assert local_points_loss(bent, gt, valid).item() > 1e-3
    # cells with fewer than min_valid valid pixels are left out; none left: 0 with a gradient path
    sparse = valid.clone()
    sparse[:, :8, :8] = False
    assert local_points_loss(bent, gt, sparse).item() < 1e-6
    pred = bent.clone().requires_grad_(True)
    none = local_points_loss(pred, gt, torch.zeros_like(valid))
    none.backward()
    assert none.item() == 0.0 and pred.grad is not None
    with pytest.raises(ValueError, match="grid 5"):
        local_points_loss(gt, gt, valid, grids=(5,))
    res = moge_loss(bent, valid.float(), gt, valid, local_weight=2.0)
    assert res.local is not None and res.total.item() == pytest.approx(
        moge_loss(bent, valid.float(), gt, valid).total.item() + 2 * res.local.item(), rel=1e-5
    )
    assert moge_loss(bent, valid.float(), gt, valid).local is None  # off by default


def test_lr_schedule_warmup_then_cosine():
    cfg = TrainConfig(out="x", steps=110, warmup=10, min_lr_ratio=0.1)
    assert lr_factor(0, cfg) == pytest.approx(0.1) and lr_factor(9, cfg) == pytest.approx(1.0)
    assert lr_factor(10, cfg) == pytest.approx(1.0) and lr_factor(110, cfg) == pytest.approx(0.1)
    assert lr_factor(60, cfg) == pytest.approx(0.55)


def test_dataset_mix_follows_weights_and_reshuffles_each_epoch(data):
    a, b = _pairs(data, seed=0), _pairs(data, seed=1)
    mix = DatasetMix([a, b], [3, 1], epoch_size=400, seed=0)
    order = mix.epoch_order(0)
    from_a = sum(i < len(a) for i in order)
    assert len(order) == 400 and from_a == 300
    assert order != mix.epoch_order(1) and order == DatasetMix([a, b], [3, 1], epoch_size=400).epoch_order(0)
    a.set_epoch(0)
    x0 = a[0][0]["img"]
    a.set_epoch(1)
    assert not torch.equal(x0, a[0][0]["img"])  # new crops each epoch
    with pytest.raises(ValueError, match="weight"):
        DatasetMix([a], [0])


def test_torchrun_two_processes(data, tmp_path):
    out = tmp_path / "ddp"
    ck = tiny_checkpoints()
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
        "--stage",
        "mono3r",
        "--data",
        str(data),
        "--pairwise",
        str(ck["pairwise"]),
        "--monocular",
        str(ck["monocular"]),
        "--out",
        str(out),
        "--steps",
        "2",
        "--batch-size",
        "1",
        "--warmup",
        "1",
        "--log-every",
        "1",
        "--size",
        "32",
        "--quiet",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (out / "model.safetensors").is_file() and (out / "curves.png").is_file()
    assert [json.loads(x)["step"] for x in (out / "log.jsonl").read_text().splitlines()] == [1, 2]
    assert parity_file("dust3r", "models", "tiny_dpt.pth").is_file()


def test_overlap_range_selects_pairs_and_the_cli_checks_it(data, tmp_path, capsys):
    from mono3r.cli import main

    every = PairDataset(data, resolution=(32, 32), overlap_range=(0.0, 1.0))
    narrow = PairDataset(data, resolution=(32, 32), overlap_range=(0.35, 1.0))
    assert 0 < len(narrow.pairs) < len(every.pairs) and set(narrow.pairs) <= set(every.pairs)
    args = ["train", "--stage", "pairwise", "--data", str(data), "--out", str(tmp_path / "r"), "--steps", "1"]
    assert main(args + ["--overlap", "0.9", "0.1"]) == 2
    assert "--overlap 0.9 0.1: LO must not exceed HI" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(args + ["--overlap", "0.5", "1.5"])  # argparse: not in [0, 1]


def test_refiner_width_sizes_a_new_refiner_that_round_trips(data, tmp_path):
    from mono3r.checkpoints.mono3r import load_mono3r
    from mono3r.models.refine import RefinerConfig

    base = RefinerConfig()
    task = _mono3r_task(refiner_width=2.0)
    cfg = task.model.refiner.cfg
    assert (cfg.cond_dim, cfg.point_dim, cfg.head_dim) == (2 * base.cond_dim, 2 * base.point_dim, 2 * base.head_dim)
    assert cfg.mono_dim == _mono3r_task().model.refiner.cfg.mono_dim  # the GRU width is the features' width
    train(task, _pairs(data), _cfg(tmp_path, 1), resume=False, progress=False)
    task.export(tmp_path / "m.safetensors")
    back = load_mono3r(tmp_path / "m.safetensors")
    assert back.refiner.cfg.to_dict() == cfg.to_dict()
    ref = task.model.refiner.state_dict()
    assert all(torch.equal(v, ref[k]) for k, v in back.refiner.state_dict().items())
    assert StageSpec("mono3r").to_dict() == StageSpec("mono3r", refiner_width=1.0).to_dict()  # old states resume
    with pytest.raises(ValueError, match="--refiner-width"):
        ck = tiny_checkpoints()
        Mono3RTask(
            StageSpec("mono3r", refiner_width=2.0),
            load_pairwise(ck["pairwise"]),
            load_monocular(ck["monocular"]),
            refiner=task.model.refiner,
        )


def test_match_weight_adds_a_cross_attention_loss_that_reaches_the_decoder(data, tmp_path, capsys):
    from torch.utils.data import default_collate

    from mono3r.cli import main

    ds = _pairs(data)
    items = [ds[i] for i in range(2)]
    v1, v2 = (default_collate([it[k] for it in items]) for k in (0, 1))

    def grad_of(weight):
        torch.manual_seed(0)
        task = _pairwise_task(match_weight=weight)
        loss, parts = task.loss(v1, v2, torch.device("cpu"))
        loss.backward()
        attn = task.model.dec_blocks2[0].cross_attn
        assert not attn._forward_hooks  # the loss's hooks are gone after the call
        return parts, loss.item(), attn.projk.weight.grad.clone()

    plain, l0, g0 = grad_of(0.0)
    parts, l1, g1 = grad_of(0.5)
    assert "match" not in plain and 0 <= parts["match_acc"] <= 1
    assert parts["match"] > 0 and l1 == pytest.approx(l0 + 0.5 * parts["match"], rel=1e-5)
    assert not torch.allclose(g0, g1)  # the match term's gradient reaches the decoder's attention
    assert StageSpec("pairwise").to_dict() == StageSpec("pairwise", match_weight=0.0).to_dict()  # old states resume
    args = ["train", "--data", str(data), "--out", str(tmp_path / "r"), "--steps", "1", "--match-weight", "0.1"]
    assert main(args + ["--stage", "monocular"]) == 2
    assert "--match-weight applies to --stage pairwise only" in capsys.readouterr().err


def test_a_training_state_starts_a_new_run_from_its_weights(data, tmp_path):
    from mono3r.cli import main
    from mono3r.models import MoGeV1
    from mono3r.train.state import is_train_state, load_state_weights

    first, second = tmp_path / "first", tmp_path / "second"
    args = ["train", "--stage", "monocular", "--data", str(data), "--size", "28", "--batch-size", "1", "--quiet"]
    assert main(args + ["--out", str(first), "--steps", "1"]) == 0
    state = first / "state.safetensors"
    assert is_train_state(state) and not is_train_state(first / "model.safetensors")
    assert not is_train_state(first / "log.jsonl")  # not safetensors at all: no error, just False
    trained = load_state_weights(state, MoGeV1(**MINI_MONOCULAR)).state_dict()
    exported = load_monocular(first / "model.safetensors").state_dict()
    assert all(torch.equal(trained[k], v) for k, v in exported.items())
    # stage_weights reads either file the same way (what --init / --monocular and the bench take)
    from mono3r.train.stages import stage_weights

    for source in (state, first / "model.safetensors"):
        got = stage_weights(source, "monocular").state_dict()
        assert all(torch.equal(got[k], v) for k, v in exported.items())
    with pytest.raises(ValueError, match="expected 'pairwise' or 'monocular'"):
        stage_weights(state, "mono3r")
    # --init STATE: the new run starts from those weights (a tiny step keeps it near them),
    # with its own optimizer, position and log
    assert main(args + ["--out", str(second), "--steps", "1", "--init", str(state), "--lr", "1e-7"]) == 0
    after = load_monocular(second / "model.safetensors").state_dict()
    fresh = MoGeV1(**MINI_MONOCULAR).state_dict()
    k = next(k for k in after if k.endswith("weight") and after[k].ndim > 1)
    assert (after[k] - trained[k]).abs().max() < 1e-4 < (fresh[k] - trained[k]).abs().max()
    assert json.loads((second / "run.json").read_text())["position"]["step"] == 1
    with pytest.raises(CheckpointError, match="not a mono3r training state"):
        load_state_weights(first / "model.safetensors", MoGeV1(**MINI_MONOCULAR))


def test_mono3r_init_with_another_monocular_branch(data, tmp_path):
    from mono3r.checkpoints.moge import save_monocular
    from mono3r.cli import main
    from mono3r.models import Mono3R

    task = _mono3r_task()
    task.export(tmp_path / "m.safetensors")
    other = load_monocular(tiny_checkpoints()["monocular"])
    with torch.no_grad():
        for p in other.parameters():
            p.add_(0.01 * torch.randn_like(p))
    save_monocular(other, tmp_path / "other.safetensors")
    out = tmp_path / "run"
    args = ["train", "--stage", "mono3r", "--data", str(data), "--size", "32", "--batch-size", "2", "--quiet"]
    args += ["--init", str(tmp_path / "m.safetensors"), "--monocular", str(tmp_path / "other.safetensors")]
    assert main(args + ["--out", str(out), "--steps", "1", "--trainable", "refiner"]) == 0
    got = Mono3R.load(out / "model.safetensors")
    ref = other.state_dict()
    assert all(torch.equal(v, ref[k]) for k, v in got.monocular.state_dict().items())  # swapped in, frozen
    base = task.model.pairwise.state_dict()
    assert all(torch.equal(v, base[k]) for k, v in got.pairwise.state_dict().items())  # Opt.2: untouched
    moved = [k for k, v in got.refiner.state_dict().items() if not torch.equal(v, task.model.refiner.state_dict()[k])]
    assert moved  # the refiner it started from was trained on


def test_refiner_anchor_is_set_by_the_stage_and_stored(data, tmp_path):
    from mono3r.cli import main
    from mono3r.models import Mono3R

    task = _mono3r_task()
    assert task.model.refiner.cfg.anchor == "none"  # the paper's refinement by default
    task.export(tmp_path / "m.safetensors")
    out = tmp_path / "run"
    args = ["train", "--stage", "mono3r", "--data", str(data), "--size", "32", "--batch-size", "2", "--quiet"]
    args += ["--init", str(tmp_path / "m.safetensors"), "--trainable", "refiner", "--out", str(out), "--steps", "2"]
    assert main(args + ["--refiner-anchor", "sim3"]) == 0
    got = Mono3R.load(out / "model.safetensors")
    assert got.refiner.cfg.anchor == "sim3" and not got.refiner.is_identity()
    assert json.loads((out / "run.json").read_text())["stage"]["refiner_anchor"] == "sim3"
    # Without the flag a run from an anchored model keeps its anchor (training it on must not
    # silently turn it into the paper's refinement); the flag can still turn it off.
    args[args.index(str(tmp_path / "m.safetensors"))] = str(out / "model.safetensors")
    for flag, want in (([], "sim3"), (["--refiner-anchor", "none"], "none")):
        again = tmp_path / f"again_{want}"
        args[args.index("--out") + 1] = str(again)
        assert main(args + flag) == 0
        assert Mono3R.load(again / "model.safetensors").refiner.cfg.anchor == want
    assert "refiner_anchor" not in StageSpec("mono3r").to_dict()  # old states resume
    with pytest.raises(ValueError, match="anchor='rigid'"):
        _mono3r_task(refiner_anchor="rigid")
    with pytest.raises(SystemExit):
        main(args + ["--refiner-anchor", "rigid"])  # argparse: not a choice
