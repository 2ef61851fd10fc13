"""The pair loader reads DUSt3R's preprocessed training layouts (tiny fake scenes written here)."""

from __future__ import annotations

import json

import numpy as np
import PIL.Image
import pytest

from mono3r.data import dust3r_dataset, render_scene
from mono3r.data.dust3r_layouts import LAYOUTS, write_exr_depth


@pytest.fixture(scope="module")
def views():
    return render_scene("indoor", n_views=6, size=(48, 64), seed=9)


def _jpg(path, v):  # lossless PNG bytes under the expected name; PIL reads by content
    path.parent.mkdir(parents=True, exist_ok=True)
    PIL.Image.fromarray(v.image).save(path, format="PNG")


def _png16(path, depth_mm):
    path.parent.mkdir(parents=True, exist_ok=True)
    PIL.Image.fromarray(np.round(depth_mm).clip(0, 65535).astype(np.uint16)).save(path)


def write_layout(name, root, views):
    """Write ``views`` in layout ``name``; returns the key of view k for the checks."""
    if name == "co3d":
        frames = list(range(0, 6 * 5, 5))[:6]
        (root / "selected_seqs_train.json").write_text(json.dumps({"chair": {"seq1": frames}}))
        d = root / "chair" / "seq1"
        for f, v in zip(frames, views):
            _jpg(d / "images" / f"frame{f:06d}.jpg", v)
            mx = float(v.depth.max())
            np.savez(
                d / "images" / f"frame{f:06d}.npz", camera_pose=v.cam2world, camera_intrinsics=v.K, maximum_depth=mx
            )
            _png16(d / "depths" / f"frame{f:06d}.jpg.geometric.png", v.depth / mx * 65535)
            (d / "masks").mkdir(exist_ok=True)
            PIL.Image.fromarray(np.full(v.depth.shape, 255, np.uint8)).save(d / "masks" / f"frame{f:06d}.png")
        return lambda k: ("chair", "seq1", frames[k]), 65535
    if name in ("scannetpp", "arkitscenes"):
        base = root if name == "scannetpp" else root / "Training"
        names = [f"DSC{k:05d}" if name == "scannetpp" else f"frame_{k}.png" for k in range(len(views))]
        for n, v in zip(names, views):
            if name == "scannetpp":
                _jpg(base / "sceneA" / "images" / f"{n}.jpg", v)
                _png16(base / "sceneA" / "depth" / f"{n}.png", v.depth * 1000)
            else:
                _jpg(base / "sceneA" / "vga_wide" / n.replace(".png", ".jpg"), v)
                _png16(base / "sceneA" / "lowres_depth" / n, v.depth * 1000)
        pairs = np.array([[0, 1, 0], [1, 2, 0], [2, 4, 0]])
        np.savez(
            base / "all_metadata.npz",
            scenes=np.array(["sceneA"]),
            sceneids=np.zeros(len(views), int),
            images=np.array(names),
            intrinsics=np.stack([v.K for v in views]),
            trajectories=np.stack([v.cam2world for v in views]),
            pairs=pairs,
        )
        return lambda k: k, 1000
    exr = {}
    if name == "blendedmvs":
        d = root / f"{0x5A:08x}{0x1234:016x}"
        d.mkdir(parents=True)
        for k, v in enumerate(views):
            _jpg(d / f"{k:08d}.jpg", v)
            write_exr_depth(d / f"{k:08d}.exr", v.depth)
            np.savez(
                d / f"{k:08d}.npz", intrinsics=v.K, R_cam2world=v.cam2world[:3, :3], t_cam2world=v.cam2world[:3, 3]
            )
        dt = np.dtype([("seq_high", "<u4"), ("seq_low", "<u8"), ("img1", "<u4"), ("img2", "<u4"), ("score", "<f4")])
        np.save(root / "blendedmvs_pairs.npy", np.array([(0x5A, 0x1234, 0, 1, 0.5), (0x5A, 0x1234, 2, 3, 0.4)], dt))
        return lambda k: (0x5A, 0x1234, k), exr
    if name in ("megadepth", "waymo"):
        d = root / ("0001/dense0" if name == "megadepth" else "segment-1")
        d.mkdir(parents=True)
        stems = [f"img{k}" for k in range(len(views))]
        for s, v in zip(stems, views):
            _jpg(d / f"{s}.jpg", v)
            write_exr_depth(d / f"{s}.exr", v.depth)
            np.savez(d / f"{s}.npz", intrinsics=v.K, cam2world=v.cam2world)
        if name == "megadepth":
            dt = np.dtype([("scene_id", "<i4"), ("im1_id", "<i4"), ("im2_id", "<i4"), ("score", "<f4")])
            np.savez(
                root / "all_metadata.npz",
                scenes=np.array(["0001 dense0"]),
                images=np.array(stems),
                pairs=np.array([(0, 0, 1, 0.5), (0, 1, 3, 0.3)], dt),
            )
            return lambda k: (0, k), exr
        np.savez(
            root / "waymo_pairs.npz",
            scenes=np.array(["segment-1"]),
            frames=np.array(stems),
            pairs=np.array([[0, 0, 1], [0, 2, 3]]),
        )
        return lambda k: (0, k), exr
    if name == "staticthings3d":
        for k, v in enumerate(views):
            cam = "left" if k % 2 == 0 else "right"
            d = root / "TRAIN" / "A" / "0007" / cam
            d.mkdir(parents=True, exist_ok=True)
            _jpg(d / f"{k:04d}_clean.jpg", v)
            write_exr_depth(d / f"{k:04d}.exr", v.depth)
            np.savez(d / f"{k:04d}.npz", intrinsics=v.K, cam2world=v.cam2world)
        dt = np.dtype([("scene", "S1"), ("seq", "<u4"), ("cam1", "S1"), ("im1", "<u4"), ("cam2", "S1"), ("im2", "<u4")])
        np.save(
            root / "staticthings_pairs.npy", np.array([(b"A", 7, b"l", 0, b"r", 1), (b"A", 7, b"l", 2, b"r", 3)], dt)
        )
        return lambda k: ("A", 7, "left" if k % 2 == 0 else "right", k), exr
    raise AssertionError(name)


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_layout_round_trip(name, views, tmp_path):
    key_of, quant = write_layout(name, tmp_path, views)
    layout = LAYOUTS[name](tmp_path)
    assert len(layout.pairs) >= 1
    for k in (0, 1):
        v = layout.load(key_of(k))
        ref = views[k]
        assert np.array_equal(v["image"], ref.image)
        assert np.allclose(v["K"], ref.K) and np.allclose(v["cam2world"], ref.cam2world, atol=1e-6)
        tol = 1e-5 if isinstance(quant, dict) else (ref.depth.max() / quant if quant == 65535 else 1e-3)
        assert np.abs(v["depth"] - ref.depth).max() <= tol + 1e-6
    ds = dust3r_dataset(name, tmp_path, resolution=(48, 48), scale_range=(1.0, 1.0), jitter=False)
    v1, v2 = ds[0]
    assert v1["img"].shape == (3, 48, 48) and v1["valid_mask"].any()
    # world points of the crop reproject onto pixel centres of the stored view
    a_key = ds.pairs[0][0]
    full = layout.load(a_key)
    pts = v1["pts3d"].numpy().reshape(-1, 3)[v1["valid_mask"].numpy().reshape(-1)]
    w2c = np.linalg.inv(full["cam2world"])
    cam = pts @ w2c[:3, :3].T + w2c[:3, 3]
    uv = cam[:, :2] / cam[:, 2:3] * np.diag(full["K"])[:2] + full["K"][:2, 2]
    assert np.abs(uv - np.floor(uv) - 0.5).max() < 1e-3


def test_unknown_dataset_name():
    with pytest.raises(ValueError, match="unknown dataset"):
        dust3r_dataset("imagenet", ".")
