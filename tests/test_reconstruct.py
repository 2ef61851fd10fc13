"""``mono3r reconstruct`` end to end on the tiny parity checkpoints; every output opens in its reader."""

from __future__ import annotations

import json

import numpy as np
import PIL.Image
import pytest
import torch
from conftest import parity_file, tiny_checkpoint_args, tiny_checkpoints

from mono3r.cli import main
from mono3r.io.scene import Scene


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    d = tmp_path_factory.mktemp("photos")
    yy, xx = np.mgrid[0:96, 0:128]
    for k in range(4):
        img = np.stack([np.sin(xx / 9 + k) * 120 + 128, np.cos(yy / 7 - k) * 120 + 128, (xx + yy + 10 * k) % 255], -1)
        PIL.Image.fromarray(img.astype(np.uint8)).save(d / f"im{k}.png")
    return d


@pytest.fixture(scope="module")
def reconstruction(photos, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    rc = main(
        [
            "reconstruct",
            str(photos),
            *tiny_checkpoint_args(),
            "--out",
            str(out),
            "--size",
            "64",
            "--min-conf",
            "1.0",
            "--quiet",
        ]
    )
    assert rc == 0
    return out


def test_outputs_open_in_their_readers(reconstruction):
    import pycolmap
    import trimesh

    out = reconstruction
    cams = json.loads((out / "cameras.json").read_text())["views"]
    assert [c["name"] for c in cams] == [f"im{k}.png" for k in range(4)]
    for c in cams:
        c2w = np.array(c["cam2world"])
        assert c2w.shape == (4, 4) and np.allclose(c2w[:3, :3] @ c2w[:3, :3].T, np.eye(3), atol=1e-5)
        assert np.array(c["K"]).shape == (3, 3) and (c["width"], c["height"]) == (128, 96)  # the photo
        assert (c["network"]["width"], c["network"]["height"]) == (64, 48) and c["crop"] == [0, 0, 128, 96]
    # PLY and GLB through trimesh
    ply = trimesh.load(out / "points.ply")
    assert len(ply.vertices) == 4 * 48 * 64
    glb = trimesh.load(out / "scene.glb")
    assert "points" in glb.geometry and sum(k.startswith("camera_") for k in glb.geometry) == 4
    # COLMAP: pycolmap reads it; every 3D point lies in front of its camera and reprojects
    # onto its 2D observation; the points left out are exactly those behind their camera
    rec = pycolmap.Reconstruction(str(out / "colmap"))
    scene = Scene.load(out / "scene.npz")
    assert rec.num_images() == 4 and rec.num_points3D() == int((scene.mask & (scene.depth > 0)).sum()) > 0
    worst = 0.0
    for p3 in rec.points3D.values():
        el = p3.track.elements[0]
        image = rec.images[el.image_id]
        xy = image.points2D[el.point2D_idx].xy
        world_to_cam = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
        cam = rec.cameras[image.camera_id]
        xyz_cam = np.asarray(world_to_cam * p3.xyz)
        proj = cam.img_from_cam(xyz_cam)
        assert proj is not None, "a COLMAP point behind its camera"
        # The points are float32: allow their rounding, magnified by focal / depth.
        tol = 1e-2 + 1e-6 * cam.focal_length_x * np.linalg.norm(p3.xyz) / xyz_cam[2]
        worst = max(worst, float(np.abs(np.asarray(proj).reshape(-1)[:2] - np.asarray(xy)).max() / tol))
    assert worst < 1
    # COLMAP text files parse and agree with JSON poses
    from mono3r.io.colmap import read_images_txt

    imgs = read_images_txt(out / "colmap" / "images.txt")
    assert [im["name"] for im in imgs] == [f"im{k}.png" for k in range(4)]
    for im, c in zip(imgs, cams):
        assert np.allclose(im["cam2world"], np.array(c["cam2world"]), atol=1e-6)
    # depth PNGs: 16-bit with the scale in depth.json reproduce the scene's depth (a PNG holds no
    # negative values: depth behind the camera, which the random tiny models produce, is 0)
    meta = json.loads((out / "depth" / "depth.json").read_text())
    for k in range(4):
        png = np.asarray(PIL.Image.open(out / "depth" / f"im{k}_depth.png")).astype(np.float64)
        scale = meta["scale"][f"im{k}_depth.png"]
        assert np.abs(png * scale - scene.depth[k].clip(min=0)).max() <= scale
    assert (scene.depth > 0).any()
    for name in ("im0_depth_preview.png", "im0_conf.png", "im0_conf_preview.png"):
        assert PIL.Image.open(out / "depth" / name).size == (64, 48)
    html = (out / "viewer.html").read_text()
    assert "three" in html.lower() and len(html) > 100_000
    assert main(["view", str(out), "--rebuild", "--no-browser"]) == 0
    assert not list(out.rglob(".*tmp"))
    import os
    import stat

    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE((out / "points.ply").stat().st_mode) == 0o666 & ~umask


def test_scene_round_trip_and_consistency(reconstruction):
    scene = Scene.load(reconstruction / "scene.npz")
    assert scene.num_views == 4 and scene.pts3d.shape == (4, 48, 64, 3)
    # world points are the depth maps unprojected with K and cam2world
    from mono3r.geometry import depth_to_points, transform_points

    pts = transform_points(
        torch.from_numpy(scene.cam2world).float(),
        depth_to_points(torch.from_numpy(scene.depth), torch.from_numpy(scene.K).float()),
    )
    np.testing.assert_allclose(pts.numpy(), scene.pts3d, rtol=1e-4, atol=1e-4)


def test_clear_errors(photos, tmp_path, capsys):
    ck = str(parity_file("dust3r", "models", "tiny_dpt.pth"))
    one = tmp_path / "one"
    one.mkdir()
    PIL.Image.open(photos / "im0.png").save(one / "a.png")
    assert (
        main(["reconstruct", str(one), "--checkpoint", ck, "--out", str(tmp_path / "o"), "--size", "64", "--quiet"])
        == 2
    )
    assert "at least 2 images" in capsys.readouterr().err
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"nope")
    assert (
        main(
            [
                "reconstruct",
                str(photos / "im0.png"),
                str(bad),
                "--checkpoint",
                ck,
                "--out",
                str(tmp_path / "o"),
                "--size",
                "64",
                "--quiet",
            ]
        )
        == 2
    )
    assert "bad.png" in capsys.readouterr().err
    assert (
        main(
            [
                "reconstruct",
                str(photos),
                "--checkpoint",
                str(tmp_path / "missing.pth"),
                "--out",
                str(tmp_path / "o"),
                "--quiet",
            ]
        )
        == 2
    )
    assert "missing.pth" in capsys.readouterr().err


def test_mixed_aspect_ratios_and_plain_dust3r(tmp_path):
    from mono3r.multiview import reconstruct

    d = tmp_path / "mixed"
    d.mkdir()
    rng = np.random.default_rng(0)
    for k, (w, h) in enumerate([(128, 96), (96, 128), (128, 96)]):
        PIL.Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(d / f"m{k}.png")
    scene = reconstruct(d, checkpoint=parity_file("dust3r", "models", "tiny_linear.pth"), size=64, progress=False)
    assert scene.info["cropped_to_common_size"] and scene.hw == (48, 48)
    assert scene.info["model"].startswith("pairwise only")


def test_memory_limit_says_how_many_images_fit(photos):
    from mono3r.multiview import reconstruct

    with pytest.raises(MemoryError, match="allows about"):
        reconstruct(
            photos, checkpoint=parity_file("dust3r", "models", "tiny_dpt.pth"), size=64, memory_gb=1e-4, progress=False
        )


@pytest.mark.parametrize("dtype", [None, "fp32", "bf16"])
def test_reconstruct_converts_its_own_model_for_cpu(photos, monkeypatch, dtype):
    """Every precision reconstruct offers on CPU, the CLI's default 'fp32' included, runs the
    packed model it loaded: converted at load, and its heads' Winograd convs once the encoder
    is released."""
    import importlib

    rec = importlib.import_module("mono3r.multiview.reconstruct")  # the package exports a function of that name

    converted = []
    real = rec.optimize_for_cpu_inference_
    monkeypatch.setattr(rec, "optimize_for_cpu_inference_", lambda m, **kw: converted.append(m) or real(m, **kw))
    rec.reconstruct(photos, checkpoint=tiny_checkpoints()["pairwise"], size=64, dtype=dtype, iters=1, progress=False)
    assert len(converted) == 2 and converted[0] is converted[1]


def test_exports_when_no_pixel_passes_the_threshold(reconstruction, tmp_path):
    """A scene whose confidences are all below --min-conf still exports every file."""
    import trimesh

    from mono3r.io.export import export_all

    scene = Scene.load(reconstruction / "scene.npz")
    scene.mask[:] = False
    export_all(scene, tmp_path)
    glb = trimesh.load(tmp_path / "scene.glb")
    assert "points" not in glb.geometry and sum(k.startswith("camera_") for k in glb.geometry) == 4
    assert b"element vertex 0\n" in (tmp_path / "points.ply").read_bytes()[:400]
    assert (tmp_path / "colmap" / "points3D.txt").is_file() and (tmp_path / "cameras.json").is_file()


def test_half_heads_casts_every_branch_as_it_loads(photos, monkeypatch):
    """--dtype bf16 --half-heads: the staged loader hands run_pairs a MoGe whose conv heads, a
    pairwise network whose DPT heads and a refiner whose convs are bf16, and the pairwise
    predictions stay close to the fp32 ones.

    Compared before global alignment: on the tiny random models alignment is ill-conditioned and
    turns a 1.7 % difference in the pointmaps into 5-13 % in depth, depending on rounding order."""
    import importlib

    from mono3r.models import PairwiseNet
    from mono3r.models.monocular import MonocularBase

    rec = importlib.import_module("mono3r.multiview.reconstruct")
    seen = {}
    real = rec.optimize_for_cpu_inference_

    def record(m, **kwargs):
        convs = [c for c in m.modules() if isinstance(c, torch.nn.Conv2d)]
        if isinstance(m, MonocularBase):
            convs = [c for h in m.head_modules() for c in h.modules() if isinstance(c, torch.nn.Conv2d)]
        elif isinstance(m, PairwiseNet):
            convs = [c for c in m.downstream_head1.modules() if isinstance(c, torch.nn.Conv2d)]
        seen[type(m).__name__ if not isinstance(m, MonocularBase) else "monocular"] = {c.weight.dtype for c in convs}
        return real(m, **kwargs)

    preds = []
    real_run_pairs = rec.run_pairs_distributed

    def capture(*args, **kwargs):
        preds.append(real_run_pairs(*args, **kwargs))
        return preds[-1]

    monkeypatch.setattr(rec, "run_pairs_distributed", capture)
    kw = dict(checkpoint=tiny_checkpoints()["pairwise"], mono=tiny_checkpoints()["monocular"], size=64, iters=3)
    rec.reconstruct(photos, progress=False, **kw)
    monkeypatch.setattr(rec, "optimize_for_cpu_inference_", record)
    half = rec.reconstruct(photos, dtype="bf16", half_heads=True, progress=False, **kw)
    assert seen == {"monocular": {torch.bfloat16}, "PairwiseNet": {torch.bfloat16}, "Refiner": {torch.bfloat16}}
    assert np.isfinite(half.depth).all()
    ref, bf16 = preds
    for key in ("pts1", "pts2"):
        a, b = getattr(bf16, key), getattr(ref, key)
        # measured: max 2.5e-2, L2 1.7e-2 (tiny models, 3 refinement iterations)
        assert (a - b).abs().max() / b.abs().max() < 0.06 and (a - b).norm() / b.norm() < 0.04, key


@pytest.mark.parametrize("dtype", ["bf16", "fp16"])
def test_half_precision_without_native_support_warns(photos, monkeypatch, dtype):
    import importlib

    rec = importlib.import_module("mono3r.multiview.reconstruct")
    monkeypatch.setattr(rec, "cpu_has_native", lambda d: False)
    with pytest.warns(UserWarning, match=f"--dtype {dtype}: this CPU has no"):
        rec.reconstruct(
            photos, checkpoint=tiny_checkpoints()["pairwise"], size=64, dtype=dtype, iters=1, progress=False
        )


def test_pair_predictions_held_in_float16(photos, monkeypatch):
    """--pair-dtype fp16: the pairs reach alignment in float16 and the cameras stay put."""
    import importlib

    rec = importlib.import_module("mono3r.multiview.reconstruct")

    seen = []
    real = rec.global_align

    def spy(pred, **kw):
        seen.append(pred.pts1.dtype)
        return real(pred, **kw)

    monkeypatch.setattr(rec, "global_align", spy)
    ck = tiny_checkpoints()
    kw = dict(checkpoint=ck["pairwise"], size=64, progress=False)
    ref = rec.reconstruct(photos, **kw)
    half = rec.reconstruct(photos, pair_dtype="fp16", **kw)
    assert seen == [torch.float32, torch.float16]
    assert np.abs(half.cam2world[:, :3, :3] - ref.cam2world[:, :3, :3]).max() < 0.02
    assert np.allclose(half.K, ref.K, rtol=0.02)
    with pytest.raises(ValueError, match="pair_dtype"):
        rec.reconstruct(photos, pair_dtype="int8", **kw)
    strided = rec.reconstruct(photos, align_stride=2, **kw)  # full-resolution depth all the same
    assert strided.depth.shape == ref.depth.shape and np.isfinite(strided.pts3d).all()
