"""Pure-rotation training pairs (mono3r.data.turned) and the pairwise stage's --turn-pairs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import TINY_PAIRWISE

from mono3r.data import PairDataset, write_dataset
from mono3r.data.synthetic import render_scene
from mono3r.data.turned import random_turns, turn_views
from mono3r.eval.heldout import view_batch
from mono3r.eval.metrics import rotation_angle_deg
from mono3r.geometry.pointmaps import pixel_grid
from mono3r.models import PairwiseNet
from mono3r.models.pairwise import PairwiseConfig
from mono3r.train import PairwiseTask, StageSpec, TrainConfig, train

TINY = PairwiseConfig(**TINY_PAIRWISE)


@pytest.fixture(scope="module")
def views():
    return view_batch(render_scene("indoor", n_views=2, size=(48, 64), seed=900_003))


def test_random_turns_are_rotations_within_their_bounds():
    R = random_turns(np.random.default_rng(0), 200, yaw_deg=30, pitch_deg=10, roll_deg=0)
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1)
    angles = np.array([rotation_angle_deg(r) for r in R])
    assert angles.max() <= np.hypot(30, 10) + 1e-9 and angles.max() > 20  # the bounds are reached, not passed
    assert np.allclose(R[:, 1, 0], 0, atol=1e-12)  # no roll: the camera's x axis keeps y = 0


def test_identity_turn_changes_nothing(views):
    same = turn_views(views, torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
    assert torch.allclose(same["img"], views["img"], atol=1e-5)
    for key in ("pts3d", "valid_mask", "camera_pose", "labels"):
        assert torch.equal(same[key], views[key]), key
    assert torch.allclose(same["depthmap"], views["depthmap"], atol=1e-5)


def test_turned_view_sees_its_points_at_its_pixels(views):
    R = random_turns(np.random.default_rng(1), 2)
    t = turn_views(views, R)
    # the pose turned in place: same centre, rotation R on the camera side
    assert torch.allclose(t["camera_pose"][:, :3, 3], views["camera_pose"][:, :3, 3])
    rel = views["camera_pose"][:, :3, :3].double().transpose(1, 2) @ t["camera_pose"][:, :3, :3].double()
    assert torch.allclose(rel, torch.from_numpy(R), atol=1e-6)
    # each valid pixel's world point projects into the turned camera within a pixel of its centre
    w2c = torch.linalg.inv(t["camera_pose"].double())
    cam = torch.einsum("bij,bhwj->bhwi", w2c[:, :3, :3], t["pts3d"].double()) + w2c[:, None, None, :3, 3]
    uv = torch.einsum("bij,bhwj->bhwi", t["camera_intrinsics"].double(), cam)
    err = (uv[..., :2] / uv[..., 2:] - pixel_grid(48, 64, torch.float64)).norm(dim=-1)[t["valid_mask"]]
    assert t["valid_mask"].float().mean() > 0.3 and err.max() < 1.5
    assert torch.allclose(cam[..., 2][t["valid_mask"]], t["depthmap"].double()[t["valid_mask"]], atol=1e-4)
    # where the original does not reach: no ground truth and a mid-grey image
    assert not t["valid_mask"].all()
    with pytest.raises(ValueError, match=r"expected \(2, 3, 3\)"):
        turn_views(views, R[:1])


def test_turn_back_restores_the_centre_of_the_image(views):
    R = random_turns(np.random.default_rng(2), 2, yaw_deg=10, pitch_deg=5, roll_deg=0)
    back = turn_views(turn_views(views, R), R.transpose(0, 2, 1))
    ok = back["valid_mask"]
    assert ok.float().mean() > 0.5
    same = (back["pts3d"][ok] == views["pts3d"][ok]).all(-1).float().mean()
    assert same > 0.9  # nearest there and back: mostly the same pixel (a rounding may move one by one)
    assert (back["img"] - views["img"]).abs().permute(0, 2, 3, 1)[ok].mean() < 0.1  # bilinear twice: a blur
    assert torch.allclose(back["camera_pose"], views["camera_pose"], atol=1e-6)


def _pairs(tmp_path):
    write_dataset(tmp_path / "d", scenes=2, views=3, kind="object", size=(48, 64), progress=False)
    return PairDataset(tmp_path / "d", resolution=(32, 32), seed=0)


def _cfg(out, steps):
    return TrainConfig(out=str(out), steps=steps, batch_size=4, lr=1e-3, warmup=1, save_every=100, log_every=1)


def test_pairwise_stage_turns_the_drawn_pairs_and_resumes_exactly(tmp_path):
    pairs = _pairs(tmp_path)
    loader = torch.utils.data.DataLoader(pairs, batch_size=4)
    v1, v2 = next(iter(loader))
    task = PairwiseTask(StageSpec("pairwise", turn_prob=0.5), PairwiseNet(TINY))
    task.seed = 3
    counts = []
    for task.step in range(20):
        counts.append(sum(s.endswith("/turned") for s in task.turned_pairs(v1, v2)["instance"]))
    assert 20 < sum(counts) < 60 and any(0 < c < 4 for c in counts)  # about half of 80 pairs
    task.step = next(k for k, c in enumerate(counts) if 0 < c < 4)
    mixed = task.turned_pairs(v1, v2)
    turned = [s.endswith("/turned") for s in mixed["instance"]]
    for b, t in enumerate(turned):
        # a turned pair's view 2 comes from view 1 (its camera centre), the others are untouched
        src = v1 if t else v2
        assert torch.allclose(mixed["camera_pose"][b, :3, 3], src["camera_pose"][b, :3, 3])
        if not t:
            assert torch.equal(mixed["img"][b], v2["img"][b])
    again = task.turned_pairs(v1, v2)
    assert torch.equal(again["img"], mixed["img"])  # the seed and step decide, not the caller's RNG

    def make():
        torch.manual_seed(0)
        return PairwiseTask(StageSpec("pairwise", turn_prob=0.5), PairwiseNet(TINY))

    straight = train(make(), pairs, _cfg(tmp_path / "a", 4), resume=False, progress=False)["history"]
    train(make(), pairs, _cfg(tmp_path / "b", 2), resume=False, progress=False)
    resumed = train(make(), pairs, _cfg(tmp_path / "b", 4), progress=False)["history"]
    assert [h["loss"] for h in resumed] == [h["loss"] for h in straight]
    assert "turn_prob" not in StageSpec("pairwise").to_dict()  # older states resume


def test_cli_turn_pairs_is_for_the_pairwise_stage(tmp_path, capsys):
    from mono3r.cli import main

    _pairs(tmp_path)
    base = ["train", "--data", str(tmp_path / "d"), "--steps", "1", "--batch-size", "2", "--size", "32", "--quiet"]
    assert main(base + ["--stage", "pairwise", "--turn-pairs", "1", "--out", str(tmp_path / "p")]) == 0
    capsys.readouterr()
    assert main(base + ["--stage", "monocular", "--turn-pairs", "0.5", "--out", str(tmp_path / "m")]) == 2
    assert "--turn-pairs applies to --stage pairwise only" in capsys.readouterr().err
    with pytest.raises(SystemExit) as refused:
        main(base + ["--stage", "pairwise", "--turn-pairs", "1.5", "--out", str(tmp_path / "x")])
    assert refused.value.code == 2 and "expected a number in [0, 1]" in capsys.readouterr().err


def test_pan_trajectory_turns_one_camera_in_place(tmp_path, capsys):
    from mono3r.cli import main

    views = render_scene("indoor", n_views=4, size=(48, 64), seed=900_004, trajectory_kind="pan")
    centres = np.stack([v.cam2world[:3, 3] for v in views])
    assert np.allclose(centres, centres[0])
    angles = [rotation_angle_deg(views[0].cam2world[:3, :3].T @ v.cam2world[:3, :3]) for v in views[1:]]
    assert all(0 < a < 40 for a in angles)
    out = tmp_path / "pan"
    args = ["synth", "--out", str(out), "--scenes", "2", "--views", "3", "--height", "48", "--width", "64"]
    assert main(args + ["--trajectory", "pan", "--kind", "mixed", "--quiet"]) == 0
    index = json.loads((out / "index.json").read_text())
    assert [s["trajectory"] for s in index["scenes"]] == ["pan", "pan"]
    pair = PairDataset(out, resolution=(32, 32))[0]
    assert torch.allclose(pair[0]["camera_pose"][:3, 3], pair[1]["camera_pose"][:3, 3], atol=1e-5)
    with pytest.raises(ValueError, match="trajectory='spin': expected one of orbit, video, pairs, pan"):
        write_dataset(tmp_path / "x", scenes=1, views=2, trajectory="spin", progress=False)
    capsys.readouterr()
    assert main(["synth", "--out", str(tmp_path / "y"), "--scenes", "1", "--trajectory", "spin", "--quiet"]) == 2
    assert "trajectory='spin': expected one of orbit, video, pairs, pan" in capsys.readouterr().err
    assert not (tmp_path / "y").exists()  # refused before anything is written


def test_pan_with_a_baseline_moves_the_turned_cameras_by_it(tmp_path, capsys):
    from mono3r.cli import main
    from mono3r.data.synthetic import make_scene

    pure = render_scene("indoor", n_views=4, size=(48, 64), seed=900_004, trajectory_kind="pan")
    moved = render_scene("indoor", n_views=4, size=(48, 64), seed=900_004, trajectory_kind="pan", baseline=0.05)
    scale = make_scene("indoor", 900_004)[1]["scale"]
    first = moved[0].cam2world
    assert np.allclose(first, pure[0].cam2world)
    for a, b in zip(pure[1:], moved[1:], strict=True):
        # the same turns as the pure pan; the centre moved by baseline x scale, mostly sideways
        assert np.allclose(a.cam2world[:3, :3], b.cam2world[:3, :3])
        step = b.cam2world[:3, 3] - first[:3, 3]
        assert np.linalg.norm(step) == pytest.approx(0.05 * scale)
        assert abs(step[2]) < np.linalg.norm(step[:2])
    # a zero baseline draws nothing more: the pure pan of earlier datasets, bit for bit
    zero = render_scene("indoor", n_views=4, size=(48, 64), seed=900_004, trajectory_kind="pan", baseline=0.0)
    assert all(np.array_equal(a.cam2world, z.cam2world) for a, z in zip(pure, zero, strict=True))

    out = tmp_path / "moved"
    args = ["synth", "--out", str(out), "--scenes", "1", "--views", "2", "--height", "48", "--width", "64", "--quiet"]
    assert main(args + ["--trajectory", "pan", "--baseline", "0.1"]) == 0
    assert json.loads((out / "index.json").read_text())["scenes"][0]["baseline"] == 0.1
    capsys.readouterr()
    assert main(["synth", "--out", str(tmp_path / "z"), "--baseline", "0.1", "--quiet"]) == 2
    assert "baseline=0.1: expected a number >= 0 with trajectory 'pairs' or 'pan'" in capsys.readouterr().err
    assert not (tmp_path / "z").exists()
