"""Benchmark loaders (round trip through the official layouts) and the evaluation runner."""

from __future__ import annotations

import csv
import dataclasses
import json
import warnings

import numpy as np
import pytest
import torch
from conftest import parity_file, tiny_checkpoint_args

from mono3r.data.synthetic import intrinsics, look_at, make_scene, render_view
from mono3r.eval.benchmarks import (
    KINECT_K,
    SEVENSCENES_RGB_K,
    load_7scenes,
    load_nrgbd,
    sample_frames,
    write_7scenes,
    write_nrgbd,
)
from mono3r.eval.runner import method_folder


def _views(h, w, K, n=3, seed=2):
    geo, bounds, diff, rng = make_scene("indoor", seed)
    light = np.array([0.4, 0.3, 0.85]) / np.linalg.norm([0.4, 0.3, 0.85])
    poses = [look_at([0.5 * k - 0.5, -1.0, 1.5], [0, 1.0, 1.0]) for k in range(n)]
    return [render_view(geo, c2w, K, h, w, diff, light) for c2w in poses]


def _check_round_trip(views, seq):
    assert len(seq.frames) == len(views)
    for v, f in zip(views, seq.frames):
        fr = f.load()
        assert np.allclose(fr["cam2world"], v.cam2world, atol=1e-9) and np.allclose(fr["K"], v.K)
        assert np.array_equal(fr["image"], v.image)
        # a known 3D point (unprojected from the GT depth of pixel p) reprojects onto p
        ys, xs = np.nonzero(v.valid)
        i = len(ys) // 2
        d = v.depth[ys[i], xs[i]]
        cam = np.array([(xs[i] + 0.5 - v.K[0, 2]) / v.K[0, 0] * d, (ys[i] + 0.5 - v.K[1, 2]) / v.K[1, 1] * d, d])
        world = v.cam2world[:3, :3] @ cam + v.cam2world[:3, 3]
        w2c = np.linalg.inv(fr["cam2world"])
        pc = w2c[:3, :3] @ world + w2c[:3, 3]
        uv = pc[:2] / pc[2] * np.diag(fr["K"])[:2] + fr["K"][:2, 2]
        assert np.abs(uv - [xs[i] + 0.5, ys[i] + 0.5]).max() < 1e-4
        assert abs(fr["depth"][ys[i], xs[i]] - d) < 1e-3  # millimetre storage
        assert fr["valid"].sum() == v.valid.sum()


def test_7scenes_reads_test_split_and_registered_depth(tmp_path):
    views = _views(480, 640, SEVENSCENES_RGB_K)
    write_7scenes(views, tmp_path, "chess", "seq-03")
    write_7scenes(views[:2], tmp_path, "chess", "seq-01", test=False)  # a training sequence
    assert (tmp_path / "chess" / "TestSplit.txt").read_text().split() == ["sequence3"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the protocol's layout raises no warning
        seqs = load_7scenes(tmp_path)
    assert [s.name for s in seqs] == ["chess/seq-03"]
    assert np.array_equal(seqs[0].frames[0].load()["K"], SEVENSCENES_RGB_K)
    _check_round_trip(views, seqs[0])


def test_7scenes_drops_depth_beyond_10m(tmp_path):
    v = _views(480, 640, SEVENSCENES_RGB_K, n=1)[0]
    depth = v.depth.copy()
    far = np.zeros_like(v.valid)
    far[:40] = True
    depth[far] = 12.0  # 12 m: stored fine in uint16 mm, outside the protocol's range
    depth[40:50] = 0.0005  # below 1 mm
    valid = v.valid | far
    write_7scenes([dataclasses.replace(v, depth=depth, valid=valid)], tmp_path, "fire", "seq-01")
    fr = load_7scenes(tmp_path)[0].frames[0].load()
    assert not fr["valid"][:50].any() and (fr["depth"][:50] == 0).all()
    assert fr["valid"][50:].sum() == v.valid[50:].sum()


def test_7scenes_raw_depth_is_read_with_the_depth_camera_and_a_warning(tmp_path):
    views = _views(48, 64, KINECT_K, n=2)
    write_7scenes(views, tmp_path, "heads", "seq-02", projected=False)
    with pytest.warns(UserWarning, match="depth.proj.png"):
        (seq,) = load_7scenes(tmp_path)
    assert np.array_equal(seq.frames[0].load()["K"], KINECT_K)


def test_nrgbd_round_trip_converts_opengl_poses(tmp_path):
    views = _views(48, 64, intrinsics(48, 64, 60))
    write_nrgbd(views, tmp_path, "breakfast_room")
    poses_gl = np.loadtxt(tmp_path / "breakfast_room" / "poses.txt").reshape(-1, 4, 4)
    assert not np.allclose(poses_gl[0], views[0].cam2world)  # stored in OpenGL axes
    (seq,) = load_nrgbd(tmp_path)
    _check_round_trip(views, seq)


def test_frame_sampling_is_fixed_and_recorded():
    a = sample_frames(100, 10, 0, "chess/seq-01")
    assert a == sample_frames(100, 10, 0, "chess/seq-01") and len(set(a)) == 10
    assert a != sample_frames(100, 10, 0, "fire/seq-01") and a != sample_frames(100, 10, 1, "chess/seq-01")
    assert sample_frames(4, 10, 0, "x") == [0, 1, 2, 3]


def test_missing_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no 7Scenes test sequences"):
        load_7scenes(tmp_path)
    with pytest.raises(FileNotFoundError, match="no 7Scenes test sequences"):
        load_7scenes(tmp_path / "not-there")


def test_eval_synthetic_end_to_end(tmp_path, capsys):
    from mono3r.cli import main

    args = [
        "eval",
        "--benchmark",
        "synthetic",
        *tiny_checkpoint_args(),
        "--out",
        str(tmp_path),
        "--frames",
        "3",
        "--max-sequences",
        "2",
        "--size",
        "64",
        "--iters",
        "3",
        "--quiet",
    ]
    assert main(args) == 0
    table = (tmp_path / "summary.md").read_text().splitlines()
    assert table[0].startswith("| Dataset | Method | mAA30") and table[4].startswith("| synthetic | Δ |")
    ck = tiny_checkpoint_args()[1]  # rows are named by the checkpoint as given
    names = {"mono3r": ck, "dust3r": f"{ck} (refinement off)"}
    per = {m: sorted((tmp_path / method_folder(n)).glob("*.json")) for m, n in names.items()}
    assert all(len(v) == 2 for v in per.values())
    frames = json.loads((tmp_path / "frames" / "indoor-textureless.json").read_text())
    assert len(frames["frame_ids"]) == 3 and frames["seed"] == 0
    # the Δ row is computed from the per-sequence files
    mean = {m: np.mean([json.loads(f.read_text())["metrics"]["acc_mean"] for f in fs]) for m, fs in per.items()}
    rows = {r["method"]: r for r in csv.DictReader(open(tmp_path / "summary.csv"))}
    assert set(rows) == {*names.values(), "Δ"}
    assert abs(float(rows["Δ"]["acc_mean"]) - (mean["mono3r"] - mean["dust3r"])) < 1e-6
    # resumable: a finished sequence is not recomputed
    stamp = per["mono3r"][0].stat().st_mtime_ns
    assert main(args) == 0
    assert per["mono3r"][0].stat().st_mtime_ns == stamp
    assert "Depth AbsRel by surface class" in capsys.readouterr().out


def test_nrgbd_clips_depth_at_10m(tmp_path):
    v = _views(48, 64, intrinsics(48, 64, 60), n=1)[0]
    depth = v.depth.copy()
    depth[:5] = 10.5
    write_nrgbd([dataclasses.replace(v, depth=depth, valid=v.valid | (depth > 10))], tmp_path, "kitchen")
    fr = load_nrgbd(tmp_path)[0].frames[0].load()
    assert not fr["valid"][:5].any() and (fr["depth"][:5] == 0).all()
    assert np.array_equal(fr["valid"][5:], v.valid[5:])


def test_nrgbd_scenes_keep_their_own_intrinsics(tmp_path):
    a = _views(48, 64, intrinsics(48, 64, 60), n=2)
    b = _views(48, 64, intrinsics(48, 64, 80), n=2, seed=3)
    write_nrgbd(a, tmp_path, "a_scene")
    write_nrgbd(b, tmp_path, "b_scene")
    sa, sb = load_nrgbd(tmp_path)
    assert np.allclose(sa.frames[0].load()["K"], a[0].K) and np.allclose(sb.frames[1].load()["K"], b[1].K)
    assert np.allclose(sa.frames[1].load()["cam2world"], a[1].cam2world)


@pytest.mark.parametrize("depth_format", ["npy", "pfm"])
def test_dtu_round_trip_in_millimetres(tmp_path, depth_format):
    from mono3r.eval.benchmarks import erode_mask, load_dtu, write_dtu

    views = _views(48, 64, intrinsics(48, 64, 60), n=11)
    write_dtu(views, tmp_path, scan=1, depth_format=depth_format)
    assert (tmp_path / "scan1" / "depths" / f"00000005.{depth_format}").is_file()
    (seq,) = load_dtu(tmp_path)
    # every view is a frame: the runner draws its 10 with the seed
    assert seq.units == "mm" and [f.name for f in seq.frames] == [f"{k:08d}" for k in range(11)]
    fr, v = seq.frames[5].load(), views[5]
    assert np.array_equal(fr["valid"], erode_mask(v.valid))
    mm = v.cam2world.copy()
    mm[:3, 3] *= 1000
    assert np.allclose(fr["cam2world"], mm, atol=1e-6) and np.allclose(fr["K"], v.K)
    ys, xs = np.nonzero(fr["valid"])
    i = len(ys) // 3
    d = fr["depth"][ys[i], xs[i]]
    assert abs(d - 1000 * v.depth[ys[i], xs[i]]) < 1e-2
    cam = np.array(
        [(xs[i] + 0.5 - fr["K"][0, 2]) / fr["K"][0, 0] * d, (ys[i] + 0.5 - fr["K"][1, 2]) / fr["K"][1, 1] * d, d]
    )
    world = fr["cam2world"][:3, :3] @ cam + fr["cam2world"][:3, 3]
    w2c = np.linalg.inv(fr["cam2world"])
    pc = w2c[:3, :3] @ world + w2c[:3, 3]
    assert np.abs(pc[:2] / pc[2] * np.diag(fr["K"])[:2] + fr["K"][:2, 2] - [xs[i] + 0.5, ys[i] + 0.5]).max() < 1e-4


def test_dtu_masks_are_thresholded_and_eroded_like_the_reference(tmp_path):
    cv2 = pytest.importorskip("cv2", reason="opencv-python-headless is a dev dependency: pip install -e '.[dev]'")
    from mono3r.eval.benchmarks import erode_mask, load_dtu, write_dtu

    rng = np.random.default_rng(0)
    for trial in range(5):
        m = rng.random((40, 52)) < 0.9 - 0.1 * trial
        m[5:30, 8:45] = True  # a blob that survives erosion
        ref = cv2.erode(m.astype(np.uint8), np.ones((10, 10), np.uint8), iterations=1).astype(bool)
        assert np.array_equal(erode_mask(m), ref), trial
    views = _views(48, 64, intrinsics(48, 64, 60), n=1)
    obj = np.zeros((48, 64), bool)
    obj[10:40, 12:50] = True
    write_dtu(views, tmp_path, scan=24, masks=[obj])
    fr = load_dtu(tmp_path)[0].frames[0].load()
    expected = erode_mask(obj) & views[0].valid
    assert np.array_equal(fr["valid"], expected) and expected.sum() < obj.sum()
    assert (fr["depth"][~expected] == 0).all()


def test_eth3d_and_tnt_round_trip(tmp_path):
    from mono3r.eval.benchmarks import load_eth3d, load_tnt, write_eth3d, write_tnt

    views = _views(48, 64, intrinsics(48, 64, 70))
    write_eth3d(views, tmp_path / "eth3d", "courtyard")
    (seq,) = load_eth3d(tmp_path / "eth3d")
    _check_round_trip(views, seq)
    write_tnt(views, tmp_path / "tnt", "Family")
    (seq,) = load_tnt(tmp_path / "tnt")
    fr = seq.frames[2].load()
    assert np.allclose(fr["cam2world"], views[2].cam2world, atol=1e-9) and not fr["valid"].any()


def test_colmap_reader_reads_our_export(tmp_path):
    from mono3r.io.colmap import read_cameras_txt, read_images_txt

    views = _views(48, 64, intrinsics(48, 64, 70))
    from mono3r.eval.benchmarks import write_tnt

    write_tnt(views, tmp_path, "s")
    cams = read_cameras_txt(tmp_path / "s" / "sparse" / "cameras.txt")
    ims = read_images_txt(tmp_path / "s" / "sparse" / "images.txt")
    assert len(cams) == 3 and [i["name"] for i in ims] == ["000000.png", "000001.png", "000002.png"]
    bad = tmp_path / "bad_cameras.txt"
    bad.write_text("1 OPENCV 64 48 50 50 32 24 0.1 0 0 0\n")
    with pytest.raises(ValueError, match="distortion"):
        read_cameras_txt(bad)


def test_tnt_binary_model_and_distortion_by_name(tmp_path):
    from mono3r.eval.benchmarks import load_tnt, write_tnt
    from mono3r.io.colmap import read_model

    views = _views(48, 64, intrinsics(48, 64, 70))
    write_tnt(views, tmp_path / "a", "Barn", binary=True)
    assert (tmp_path / "a" / "Barn" / "sparse" / "0" / "images.bin").is_file()
    (seq,) = load_tnt(tmp_path / "a")
    for v, f in zip(views, seq.frames):
        fr = f.load()
        assert np.allclose(fr["cam2world"], v.cam2world, atol=1e-9) and np.allclose(fr["K"], v.K)
    # zero distortion coefficients are a pinhole camera
    write_tnt(views, tmp_path / "b", "Barn", binary=True, model="OPENCV", distortion=(0, 0, 0, 0))
    cams, _ = read_model(tmp_path / "b" / "Barn" / "sparse" / "0")
    assert cams[1]["model"] == "OPENCV" and np.allclose(cams[1]["K"], views[0].K)
    write_tnt(views, tmp_path / "c", "Barn", binary=True, model="OPENCV", distortion=(0.12, 0, 0, 0))
    with pytest.raises(ValueError, match=r"camera model OPENCV with lens distortion \(0.12, 0, 0, 0\)"):
        load_tnt(tmp_path / "c")[0].frames[0].load()
    write_tnt(views, tmp_path / "d", "Barn", binary=True, model="OPENCV_FISHEYE")
    with pytest.raises(ValueError, match="OPENCV_FISHEYE is not a pinhole model"):
        load_tnt(tmp_path / "d")
    trunc = tmp_path / "a" / "Barn" / "sparse" / "0" / "images.bin"
    trunc.write_bytes(trunc.read_bytes()[:30])
    with pytest.raises(ValueError, match="truncated"):
        load_tnt(tmp_path / "a")


def test_runner_on_pose_only_benchmark(tmp_path):
    from mono3r.checkpoints import load_pairwise
    from mono3r.eval.benchmarks import write_tnt
    from mono3r.eval.runner import evaluate

    write_tnt(_views(48, 64, intrinsics(48, 64, 70)), tmp_path / "tnt", "Family")
    model = load_pairwise(parity_file("dust3r", "models", "tiny_linear.pth"))
    summary = evaluate(
        "tnt", tmp_path / "tnt", model, tmp_path / "out", n_frames=3, size=64, iters=2, progress=False, pose="pnp"
    )
    row = summary["rows"]["dust3r"]
    assert 0 <= row["mAA@30"] <= 1 and np.isnan(row["acc_mean"]) and "Δ" not in summary["rows"]
    assert "nan" in (tmp_path / "out" / "summary.md").read_text()


def test_results_belong_to_their_weights_and_limit_runs_average_their_own(tmp_path):
    from mono3r.checkpoints import load_pairwise
    from mono3r.eval.benchmarks import write_tnt
    from mono3r.eval.runner import evaluate

    for k, scene in enumerate(("Barn", "Family")):
        write_tnt(_views(48, 64, intrinsics(48, 64, 70), seed=k + 2), tmp_path / "tnt", scene)
    model = load_pairwise(parity_file("dust3r", "models", "tiny_linear.pth"))
    kw = dict(n_frames=3, size=64, iters=2, progress=False, name="mini")
    full = evaluate("tnt", tmp_path / "tnt", model, tmp_path / "out", **kw)
    assert full["rows"]["mini"]["sequences"] == 2
    barn = tmp_path / "out" / "mini" / "Barn.json"
    stamp = barn.stat().st_mtime_ns
    one = evaluate("tnt", tmp_path / "tnt", model, tmp_path / "out", max_sequences=1, **kw)
    assert one["rows"]["mini"]["sequences"] == 1 and barn.stat().st_mtime_ns == stamp  # reused, not redone
    first = json.loads(barn.read_text())["metrics"]["mAA@30"]
    assert one["rows"]["mini"]["mAA@30"] == pytest.approx(first)  # Family's file left out of this summary
    with torch.no_grad():  # "retrained" under the same name: its old results must not count
        next(model.downstream_head1.parameters()).add_(0.5)
    evaluate("tnt", tmp_path / "tnt", model, tmp_path / "out", max_sequences=1, **kw)
    assert barn.stat().st_mtime_ns != stamp


def test_pnp_recovers_ground_truth_poses():
    from mono3r.eval.poses import pnp_poses

    views = _views(48, 64, intrinsics(48, 64, 70), n=3)
    pts, Ks, c2w = [], [], []
    for v in views:
        vv, uu = np.mgrid[0:48, 0:64]
        d = v.depth.astype(np.float64)
        cam = np.stack([(uu + 0.5 - v.K[0, 2]) / v.K[0, 0] * d, (vv + 0.5 - v.K[1, 2]) / v.K[1, 1] * d, d], -1)
        world = cam @ v.cam2world[:3, :3].T + v.cam2world[:3, 3]
        world[~v.valid] = np.nan
        pts.append(world)
        Ks.append(v.K)
        c2w.append(v.cam2world)
    est = pnp_poses(np.stack(pts), np.stack(Ks))
    assert np.abs(est - np.stack(c2w)).max() < 1e-4


def test_shards_split_the_sequences_and_the_last_run_only_summarizes(tmp_path):
    from mono3r.checkpoints import load_pairwise
    from mono3r.cli import main as cli_main
    from mono3r.eval.benchmarks import write_tnt
    from mono3r.eval.runner import evaluate, parse_shard

    for k, scene in enumerate(("Barn", "Family", "Ignatius")):
        write_tnt(_views(48, 64, intrinsics(48, 64, 70), seed=k + 2), tmp_path / "tnt", scene)
    model = load_pairwise(parity_file("dust3r", "models", "tiny_linear.pth"))
    kw = dict(n_frames=3, size=64, iters=2, progress=False, name="mini")
    out = tmp_path / "out" / "mini"
    first = evaluate("tnt", tmp_path / "tnt", model, tmp_path / "out", shard=(0, 2), **kw)
    assert sorted(p.stem for p in out.glob("*.json")) == ["Barn", "Ignatius"]  # sequences 0 and 2
    assert first["rows"]["mini"]["sequences"] == 2  # the summary covers what is there so far
    evaluate("tnt", tmp_path / "tnt", model, tmp_path / "out", shard=(1, 2), **kw)
    stamps = {p.stem: p.stat().st_mtime_ns for p in out.glob("*.json")}
    assert sorted(stamps) == ["Barn", "Family", "Ignatius"]
    whole = evaluate("tnt", tmp_path / "tnt", model, tmp_path / "out", **kw)
    assert whole["rows"]["mini"]["sequences"] == 3
    assert {p.stem: p.stat().st_mtime_ns for p in out.glob("*.json")} == stamps  # nothing recomputed
    assert parse_shard("1/3") == (1, 3)
    for bad in ("2/2", "1", "a/b", "0/0", "-1/2"):
        with pytest.raises(ValueError, match="expected I/N"):
            parse_shard(bad)
    with pytest.raises(ValueError, match="shard="):
        evaluate("tnt", tmp_path / "tnt", model, tmp_path / "out", shard=(3, 2), **kw)
    with pytest.raises(SystemExit):
        cli_main(["eval", "--benchmark", "tnt", "--root", str(tmp_path / "tnt"), "--out", "x", "--shard", "2/2"])
