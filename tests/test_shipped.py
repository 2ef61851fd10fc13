"""Shipped models by name, recipes, honest labels, camera errors against gt.json, held-out
metrics, seed splits, MoGe backbones of any size."""

from __future__ import annotations

import json

import numpy as np
import PIL.Image
import pytest
import torch
from conftest import tiny_checkpoints
from safetensors.torch import save_file
from scipy.spatial.transform import Rotation

import mono3r.checkpoints.registry as registry
from mono3r.checkpoints import CheckpointError, load_monocular, load_pairwise
from mono3r.checkpoints.state_dict import ours_recipe, read_safetensors, save_ours
from mono3r.cli import main
from mono3r.data.splits import EVAL, TRAIN, check_seeds
from mono3r.data.synthetic import render_scene
from mono3r.eval.heldout import median_scaled_absrel, scale_shift_absrel, sky_iou
from mono3r.eval.metrics import camera_errors
from mono3r.models import Mono3R
from mono3r.models.monocular import MoGeV1
from mono3r.multiview import reconstruct


@pytest.fixture
def fake_weights(tmp_path, monkeypatch):
    """A weights folder holding the tiny parity models under the shipped names."""
    model = Mono3R.from_checkpoints(**tiny_checkpoints())
    with torch.no_grad():  # a trained refiner: its last conv is no longer zero
        model.refiner.delta_head[-1].weight.normal_(0, 1e-3)
    folder = tmp_path / "weights"
    model.save(folder / "mono3r-mini.safetensors")
    from mono3r.checkpoints.mono3r import save_mono3r

    save_mono3r(model, folder / "mono3r-mini.safetensors", recipe={"steps": 123}, dtype=torch.float16)
    monkeypatch.setattr(registry, "WEIGHTS_DIR", folder)
    return folder, model


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene")
    views = render_scene("indoor", n_views=3, size=(64, 64), seed=EVAL.start)
    images = []
    for k, v in enumerate(views):
        PIL.Image.fromarray(v.image).save(d / f"v{k}.png")
        images.append({"name": f"v{k}.png", "cam2world": v.cam2world.tolist(), "K": v.K.tolist()})
    (d / "gt.json").write_text(json.dumps({"images": images}))
    return d


def test_shipped_name_is_the_default_everywhere(fake_weights, scene_dir, tmp_path, capsys):
    folder, model = fake_weights
    m = Mono3R.pretrained()
    ref = model.refiner.delta_head[-1].weight.half().float()
    assert torch.equal(m.refiner.delta_head[-1].weight, ref)  # stored in fp16, loaded as fp32
    assert read_safetensors(folder / "mono3r-mini.safetensors")[0]["refiner.delta_head.2.weight"].dtype == torch.half
    scene = reconstruct(scene_dir, size=64, iters=2, progress=False)
    assert scene.info["model"] == "Mono3R (mono3r-mini)"
    assert main(["info", "mono3r-mini"]) == 0
    assert "recipe: steps" in capsys.readouterr().out
    rc = main(["reconstruct", str(scene_dir), "--out", str(tmp_path / "o"), "--size", "64", "--iters", "2", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0 and "model: mono3r-mini (the shipped default" in out
    assert "cameras vs" in out and "max rotation error" in out and out.count("rotation ") >= 3


def test_missing_shipped_model_names_itself(tmp_path, monkeypatch):
    monkeypatch.setattr(registry, "WEIGHTS_DIR", tmp_path)
    with pytest.raises(CheckpointError, match="mono3r-mini"):
        Mono3R.pretrained()
    with pytest.raises(ValueError, match="unknown shipped model"):
        Mono3R.pretrained("nope")


def test_baseline_stored_as_differences_from_the_shipped_model(fake_weights):
    folder, model = fake_weights
    net = load_pairwise(tiny_checkpoints()["pairwise"])
    with torch.no_grad():
        net.downstream_head1.dpt.head[0].weight.add_(0.5)
    path = save_ours(
        folder / "dust3r-mini.safetensors",
        net,
        "pairwise",
        net.cfg.to_dict(),
        dtype=torch.float16,
        base={"name": "mono3r-mini", "prefix": "pairwise."},
    )
    stored, _ = read_safetensors(path)
    assert 0 < len(stored) < len(net.state_dict()) / 2 and "downstream_head1.dpt.head.0.weight" in stored
    loaded = load_pairwise("dust3r-mini")
    for k, v in net.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v.half().float()), k
    # a base must be a shipped name, never a path: refused when saving and when loading
    bad = folder / "bad.safetensors"
    with pytest.raises(CheckpointError, match="shipped"):
        save_ours(bad, net, "pairwise", net.cfg.to_dict(), base={"name": "/etc/passwd", "prefix": ""})
    header = {"kind": "pairwise", "config": net.cfg.to_dict(), "base": {"name": str(path), "prefix": ""}}
    save_file(stored, str(bad), metadata={"mono3r": json.dumps(header)})
    with pytest.raises(CheckpointError, match="shipped"):
        load_pairwise(bad)
    # a new mono3r-mini under an old baseline: the shared tensors' digest no longer matches
    with torch.no_grad():
        model.pairwise.enc_norm.weight.add_(0.25)
    from mono3r.checkpoints.mono3r import save_mono3r

    save_mono3r(model, folder / "mono3r-mini.safetensors", dtype=torch.float16)
    with pytest.raises(CheckpointError, match="shared tensors have changed"):
        load_pairwise("dust3r-mini")


def test_ship_keeps_the_baseline_the_same_network_under_a_new_model(fake_weights, tmp_path):
    from mono3r.train.ship import ship

    folder, model = fake_weights
    net = load_pairwise(tiny_checkpoints()["pairwise"])
    with torch.no_grad():
        net.downstream_head1.dpt.head[0].weight.add_(0.5)
    base = {"name": "mono3r-mini", "prefix": "pairwise."}
    save_ours(folder / "dust3r-mini.safetensors", net, "pairwise", net.cfg.to_dict(), {"r": 1}, torch.float16, base)
    before = load_pairwise("dust3r-mini").state_dict()
    runs = {}
    for stage in ("pairwise", "monocular", "mono3r", "mono3r_more"):
        run = runs[stage] = tmp_path / stage
        run.mkdir()
        position = {"step": 10, "epoch": 0, "batch": 10}
        info = {"position": position, "stage": {"stage": stage.split("_")[0]}, "batch_size": 2, "world_size": 1}
        (run / "run.json").write_text(json.dumps(info))
        (run / "log.jsonl").write_text(json.dumps({"step": 10, "loss": 0.5, "time_s": 60.0}) + "\n")
    with torch.no_grad():  # the new model: another encoder and refiner
        model.pairwise.enc_norm.weight.add_(0.25)
        model.refiner.delta_head[-1].weight.add_(1e-3)
    model.save(runs["mono3r_more"] / "model.safetensors")
    res = ship(runs["pairwise"], runs["monocular"], [runs["mono3r"], runs["mono3r_more"]], out=folder)
    assert res["dust3r-mini"] == {"r": 1}  # kept with its recipe
    after = load_pairwise("dust3r-mini").state_dict()
    assert all(torch.equal(after[k], v) for k, v in before.items())  # the same network, re-based
    mono3r = res["mono3r-mini"]["stages"]["mono3r"]
    assert (mono3r["steps"], mono3r["pairs_seen"], mono3r["wall_time_s"], len(mono3r["stretches"])) == (20, 40, 120, 2)
    shipped = Mono3R.pretrained()
    assert torch.equal(shipped.refiner.delta_head[-1].weight, model.refiner.delta_head[-1].weight.half().float())
    assert "monocular_swapped_in" not in res["mono3r-mini"]
    # --swap-monocular: the last monocular run's branch replaces the one the refiner trained with
    from mono3r.checkpoints.moge import save_monocular

    with pytest.raises(FileNotFoundError, match="no state.safetensors or model.safetensors"):
        ship(runs["pairwise"], runs["monocular"], runs["mono3r_more"], out=folder, swap_monocular=True)
    newer = load_monocular(tiny_checkpoints()["monocular"])
    name = next(k for k, v in newer.state_dict().items() if v.ndim > 1 and v.is_floating_point())
    with torch.no_grad():
        newer.state_dict()[name].add_(0.125)
    save_monocular(newer, runs["monocular"] / "model.safetensors")
    res = ship(runs["pairwise"], runs["monocular"], runs["mono3r_more"], out=folder, swap_monocular=True)
    assert "put in after the mono3r stage" in res["mono3r-mini"]["monocular_swapped_in"]
    swapped = Mono3R.pretrained()
    got = swapped.monocular.state_dict()
    assert all(torch.equal(got[k], v.half().float()) for k, v in newer.state_dict().items())
    assert not torch.equal(got[name], model.monocular.state_dict()[name].half().float())
    assert torch.equal(swapped.refiner.delta_head[-1].weight, shipped.refiner.delta_head[-1].weight)
    # a branch grown deeper (mono3r.train.grow) has other shapes: it is put in whole
    from mono3r.train.grow import deepen_monocular

    depth = len(newer.backbone.blocks)
    save_monocular(deepen_monocular(newer, depth + 2), runs["monocular"] / "model.safetensors")
    ship(runs["pairwise"], runs["monocular"], runs["mono3r_more"], out=folder, swap_monocular=True)
    deeper = Mono3R.pretrained().monocular
    assert len(deeper.backbone.blocks) == depth + 2
    assert deeper.config["intermediate_layers"] != newer.intermediate_layers


def test_swap_pairwise_makes_a_continued_baseline_the_models_pairwise_branch(fake_weights, tmp_path):
    from mono3r.train.ship import main as ship_main

    folder, model = fake_weights
    save_ours(
        folder / "dust3r-mini.safetensors",
        model.pairwise,
        "pairwise",
        model.pairwise.cfg.to_dict(),
        {"name": "dust3r-mini", "stages": {"pairwise": {"steps": 5}}},
        torch.float16,
        {"name": "mono3r-mini", "prefix": "pairwise."},
    )
    net = load_pairwise("dust3r-mini")
    with torch.no_grad():  # the continuation changed the encoder too, which the mono3r stage froze
        net.enc_norm.weight.add_(0.25)
    runs = []
    for k in range(2):
        run = tmp_path / f"stretch{k}"
        run.mkdir()
        info = {"position": {"step": 10, "epoch": 0, "batch": 10}, "stage": {"stage": "pairwise"}}
        (run / "run.json").write_text(json.dumps(info | {"batch_size": 2, "world_size": 1}))
        (run / "log.jsonl").write_text(json.dumps({"step": 10, "loss": 0.5, "time_s": 60.0}) + "\n")
        runs += ["--swap-pairwise", str(run)]
    with pytest.raises(FileNotFoundError, match="stretch1: no state.safetensors or model.safetensors"):
        ship_main([*runs, "--out", str(folder)])
    save_ours(tmp_path / "stretch1" / "model.safetensors", net, "pairwise", net.cfg.to_dict())
    assert ship_main([*runs, "--out", str(folder)]) == 0
    shipped, baseline = Mono3R.pretrained(), load_pairwise("dust3r-mini")
    for k, v in net.state_dict().items():
        assert torch.equal(shipped.pairwise.state_dict()[k], v.half().float()), k
        assert torch.equal(baseline.state_dict()[k], v.half().float()), k
    # the monocular branch and the refiner stay; both recipes record the stretches
    assert torch.equal(shipped.refiner.delta_head[-1].weight, model.refiner.delta_head[-1].weight.half().float())
    recipe = ours_recipe(folder / "mono3r-mini.safetensors")
    assert recipe["steps"] == 123 and recipe["stages"]["pairwise_continued"]["steps"] == 20
    assert "refiner trained against an earlier pairwise branch" in recipe["pairwise_swapped_in"]
    base = ours_recipe(folder / "dust3r-mini.safetensors")
    assert base["stages"]["pairwise"] == {"steps": 5} and len(base["stages"]["continued"]["stretches"]) == 2


def test_untrained_refiner_is_labelled_pairwise_only(scene_dir):
    ck = tiny_checkpoints()
    with pytest.warns(UserWarning, match="identity"):
        scene = reconstruct(
            scene_dir, checkpoint=ck["pairwise"], mono=ck["monocular"], size=64, iters=1, progress=False
        )
    assert scene.info["model"].startswith("pairwise only") and "identity" in scene.info["model"]
    model = Mono3R.from_checkpoints(**ck)
    scene = reconstruct(scene_dir, model=model, size=64, iters=1, progress=False)
    assert "Mono3R" not in scene.info["model"].split("(")[0]


def test_camera_errors_known_cases():
    rng = np.random.default_rng(0)
    gt = np.tile(np.eye(4), (20, 1, 1))
    gt[:, :3, :3] = Rotation.random(20, random_state=1).as_matrix()
    gt[:, :3, 3] = rng.normal(size=(20, 3))
    sim = np.eye(4)
    sim[:3, :3] = Rotation.random(random_state=2).as_matrix()
    sim[:3, 3] = [1, -2, 3]
    pred = sim @ gt
    pred[:, :3, 3] *= 1.0
    e = camera_errors(pred, gt)
    assert e["rot_deg"].max() < 1e-5 and e["centre_err"].max() < 1e-9
    pred[7, :3, :3] = pred[7, :3, :3] @ Rotation.from_euler("z", 10, degrees=True).as_matrix()
    e = camera_errors(pred, gt)
    assert 9.0 < e["rot_deg"][7] < 10.0 and np.delete(e["rot_deg"], 7).max() < 0.6


def test_pair_relative_rotations_from_exact_and_rotated_pointmaps():
    from mono3r.eval.heldout import relative_rotations
    from mono3r.multiview.align import PairPredictions

    rng = np.random.default_rng(3)
    c2w = np.tile(np.eye(4), (3, 1, 1))
    c2w[:, :3, :3] = Rotation.random(3, random_state=4).as_matrix()
    c2w[:, :3, 3] = rng.normal(size=(3, 3))
    world = rng.normal(size=(3, 5, 6, 3)) + [0, 0, 4]  # each view's points, world frame

    def in_frame(pts, k):  # world points in camera k's frame
        return (pts - c2w[k][:3, 3]) @ c2w[k][:3, :3]

    edges = [(0, 1), (1, 0), (0, 2), (2, 0), (1, 2)]  # (1, 2) has no reverse: skipped
    pts1 = np.stack([in_frame(world[i], i) for i, _ in edges])
    pts2 = np.stack([in_frame(world[j], i) for i, j in edges])
    twist = Rotation.from_euler("x", 20, degrees=True).as_matrix()
    pts2[2] = pts2[2] @ twist.T  # pair (0, 2): view 2's points rotated by 20 deg in view 0's frame
    t = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    conf = torch.ones(len(edges), 5, 6)
    pred = PairPredictions(torch.tensor(edges), t(pts1), t(pts2), conf, conf)
    rot = relative_rotations(pred, c2w)
    assert rot.shape == (4, 3)
    true = [np.degrees(Rotation.from_matrix(c2w[i][:3, :3].T @ c2w[j][:3, :3]).magnitude()) for i, j in edges[:4]]
    assert np.allclose(rot[:, 0], true, atol=1e-3) and np.allclose(rot[[0, 1, 3], 1], rot[[0, 1, 3], 0], atol=1e-3)
    err = rot[:, 2]
    assert np.abs(err[[0, 1, 3]]).max() < 1e-3 and err[2] == pytest.approx(20.0, abs=1e-3)


def test_score_pairs_scores_every_ordered_pair_once_and_evaluate_pairs_sums_it_up():
    from mono3r.eval.heldout import evaluate_pairs, heldout_scenes, score_pairs

    net = load_pairwise("dust3r-mini").eval()
    scenes = [views[:3] for views in heldout_scenes(2, 4)]
    absrel, rot = score_pairs(net, scenes)
    assert absrel.shape == (12,) and rot.shape == (12, 3)  # 3 views: 6 ordered pairs a scene
    assert np.isfinite(absrel).all() and (absrel > 0).all()
    c2w = [np.stack([v.cam2world for v in views]) for views in scenes]
    true = [
        np.degrees(Rotation.from_matrix(c[i][:3, :3].T @ c[j][:3, :3]).magnitude())
        for c in c2w
        for i in range(3)
        for j in range(3)
        if i != j
    ]
    assert np.allclose(np.sort(rot[:, 0]), np.sort(true), atol=1e-3)
    summary = evaluate_pairs(net, scenes)
    assert summary["pairs"] == 12 and summary["absrel"] == pytest.approx(absrel.mean())
    assert summary["rel_rot_median_deg"] == pytest.approx(np.median(rot[:, 2]))


def test_predict_monocular_runs_the_branch_at_the_asked_token_count():
    from mono3r.eval.heldout import heldout_scenes, predict_monocular

    seen = []

    def branch(img, num_tokens):
        seen.append((tuple(img.shape), num_tokens))
        return "out"

    views = heldout_scenes(1, 2, size=(42, 56))[0]
    assert predict_monocular(branch, views) == "out" and predict_monocular(branch, views, 30) == "out"
    assert seen == [((2, 3, 42, 56), 12), ((2, 3, 42, 56), 30)]  # default: ceil(42 * 56 / 196) = 12


def test_scale_shift_absrel_relative_fit():
    # a view staring at a surface 10 cm away, a room 4-5 m behind it; the near surface's
    # prediction is off, the room's is exact up to scale and shift
    gt = np.array([0.1, 0.1, 0.12] + [4.0] * 7 + [5.0] * 7).reshape(1, -1)
    pred = 2 * gt + 1
    pred[0, :3] = 2 * 0.3 + 1
    valid = np.ones_like(gt, bool)
    p, g = pred[valid], gt[valid]
    for fit, w in (("depth", np.ones_like(g)), ("relative", 1 / g)):
        a, b = np.polyfit(p, g, 1, w=w)  # polyfit minimises sum (w (a p + b - g))^2
        want = np.mean(np.abs(a * p + b - g) / g)
        assert scale_shift_absrel(pred, gt, valid, fit=fit) == pytest.approx(want, rel=1e-9)
    depth_fit = scale_shift_absrel(pred, gt, valid)
    rel_fit = scale_shift_absrel(pred, gt, valid, fit="relative")
    assert rel_fit < 0.7 * depth_fit  # 0.0176 against 0.0265: the near pixels are no longer given up for the room
    assert scale_shift_absrel(3 * gt - 1, gt, valid, fit="relative") == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="fit 'disparity'"):
        scale_shift_absrel(pred, gt, valid, fit="disparity")


def test_heldout_depth_metrics_by_hand():
    gt = np.full((4, 4), 2.0)
    gt[:2] = 4.0
    valid = np.ones((4, 4), bool)
    assert median_scaled_absrel(3 * gt, gt, valid) == pytest.approx(0.0)
    assert scale_shift_absrel(3 * gt - 1, gt, valid) == pytest.approx(0.0, abs=1e-12)
    pred = gt.copy()
    pred[0, 0] = 5.0  # one pixel 25 % off; medians unchanged (3.0 either way)
    assert median_scaled_absrel(pred, gt, valid) == pytest.approx(0.25 / 16)
    a = np.zeros((2, 2), bool)
    b = a.copy()
    a[0] = True
    b[:, 0] = True
    assert sky_iou(a, b) == pytest.approx(1 / 3) and sky_iou(a & False, b & False) == 1.0


def test_seed_splits_are_disjoint_and_enforced(tmp_path, capsys):
    assert TRAIN.stop <= EVAL.start and EVAL.stop <= 1_000_000
    assert list(check_seeds("train", 10, 3)) == [10, 11, 12]
    with pytest.raises(ValueError, match="eval"):
        check_seeds("eval", EVAL.stop - 1, 2)
    rc = main(["synth", "--out", str(tmp_path / "s"), "--seed", str(TRAIN.stop - 1), "--scenes", "2", "--quiet"])
    assert rc == 2 and "train range" in capsys.readouterr().err and not (tmp_path / "s").exists()


def test_moge_backbone_of_unlisted_size_loads(tmp_path):
    from mono3r.checkpoints import save_monocular

    dims = {"embed_dim": 48, "depth": 2, "num_heads": 2}
    m = MoGeV1(encoder="dinov2_vitx14", encoder_dims=dims, dim_proj=32, dim_upsample=[32, 32, 32])
    assert m.backbone.cfg.embed_dim == 48 and len(m.backbone.blocks) == 2
    back = load_monocular(save_monocular(m, tmp_path / "m.safetensors"))
    assert all(torch.equal(a, b) for a, b in zip(m.state_dict().values(), back.state_dict().values()))
    with pytest.raises(ValueError, match="unknown DINOv2 backbone"):
        MoGeV1(encoder="dinov2_vitx14")
    with pytest.raises(ValueError, match="num_heads"):
        MoGeV1(encoder="x", encoder_dims={"embed_dim": 48, "depth": 2, "num_heads": 5})


def test_the_shipped_files_load_and_fit_the_budget():
    """The committed weights themselves (not a stand-in): all parts load, 224 px, <= 40 MB."""
    files = {name: registry.WEIGHTS_DIR / f for name, f in registry.SHIPPED.items()}
    missing = [str(f) for f in files.values() if not f.is_file()]
    assert not missing, f"shipped weights missing from the package: {missing}"
    assert files["mono3r-mini"].stat().st_size <= 40e6
    model = Mono3R.pretrained()
    assert not model.refiner.is_identity() and max(model.pairwise.cfg.img_size) == 224
    baseline = load_pairwise("dust3r-mini")
    assert baseline.cfg == model.pairwise.cfg
    differs = [k for k, v in baseline.state_dict().items() if not torch.equal(v, model.pairwise.state_dict()[k])]
    if "pairwise_swapped_in" in ours_recipe(files["mono3r-mini"]):
        assert not differs  # the continued dust3r-mini is the model's pairwise branch (model card)
    else:
        frozen = ("enc_", "patch_embed", "decoder_embed", *(f"dec_blocks{v}.{k}." for v in ("", "2") for k in (0, 1)))
        assert differs and not [k for k in differs if k.startswith(frozen)]  # both fine-tuned from one pretraining


def test_the_shipped_refiner_reshapes_views_without_moving_them():
    """mono3r-mini's refiner is Sim(3)-anchored (model card): on a held-out outdoor pair each
    refined view differs from P^0, yet its weighted similarity fit to P^0 is the identity."""
    from mono3r.eval.heldout import network_images
    from mono3r.geometry import umeyama

    model = Mono3R.pretrained()
    assert model.refiner.cfg.anchor == "sim3"
    views = render_scene("outdoor", n_views=2, size=(224, 224), seed=EVAL.start + 3)
    img = network_images(views)
    with torch.no_grad():
        out = model(img[:1], img[1:])
    for k, (conf, mask) in enumerate(((out.conf1, out.mask1), (out.conf2, out.mask2))):
        p0, pn = out.iterates[0][k], out.iterates[-1][k]
        w = (conf * mask).reshape(1, -1)
        fit = umeyama(pn.reshape(1, -1, 3).double(), p0.reshape(1, -1, 3).double(), w.double())
        depth = p0[..., 2].median().item()
        assert abs(fit.s.item() - 1) < 1e-4 and (fit.R[0] - torch.eye(3, dtype=fit.R.dtype)).abs().max() < 1e-4
        assert fit.t.abs().max().item() < 1e-4 * depth
        moved = ((pn - p0).norm(dim=-1) / p0.norm(dim=-1))[mask].median().item()
        assert moved > 1e-3, f"view {k + 1}: the refinement changed nothing ({moved:.2e})"


def test_rotations_by_angle_bins_pairs_by_true_angle():
    from mono3r.eval.heldout import rotations_by_angle

    rot = np.array([[5.0, 5.0, 1.0], [8.0, 4.0, 3.0], [40.0, 4.0, 36.0], [90.0, 45.0, 50.0], [10.0, 10.0, 0.5]])
    bins = rotations_by_angle(rot)
    assert list(bins) == [(0, 10), (10, 30), (30, 60), (60, 180)]  # 10 deg falls in [10, 30)
    assert bins[(0, 10)] == (2, 0.75, 2.0)  # median of 1.0 and 0.5; of 1 and 3 deg
    assert bins[(10, 30)] == (1, 1.0, 0.5) and bins[(30, 60)] == (1, 0.1, 36.0) and bins[(60, 180)] == (1, 0.5, 50.0)
    assert list(rotations_by_angle(rot[:2])) == [(0, 10)]  # empty bins are left out
