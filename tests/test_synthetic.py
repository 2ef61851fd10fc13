"""Synthetic scenes: exact ground truth, determinism, labels; the dataset format and loader."""

from __future__ import annotations

import numpy as np
import pytest

from mono3r.data import Difficulty, PairDataset, render_scene, write_dataset
from mono3r.data.synthetic import make_scene


@pytest.mark.parametrize("kind", ["indoor", "object", "outdoor"])
def test_ground_truth_reprojects_exactly(kind):
    views = render_scene(kind, n_views=3, size=(48, 64), seed=4)
    geo, *_ = make_scene(kind, 4)
    checked = 0
    for a, b in ((0, 1), (1, 2), (2, 0)):
        va, vb = views[a], views[b]
        vv, uu = np.nonzero(va.valid)
        sel = np.arange(0, len(vv), 7)
        vv, uu = vv[sel], uu[sel]
        d = va.depth[vv, uu].astype(np.float64)
        K = va.K
        cam = np.stack([(uu + 0.5 - K[0, 2]) / K[0, 0] * d, (vv + 0.5 - K[1, 2]) / K[1, 1] * d, d], -1)
        world = cam @ va.cam2world[:3, :3].T + va.cam2world[:3, 3]
        w2c = np.linalg.inv(vb.cam2world)
        pb = world @ w2c[:3, :3].T + w2c[:3, 3]
        front = pb[:, 2] > 1e-3
        uvb = pb[front, :2] / pb[front, 2:3] * np.diag(vb.K)[:2] + vb.K[:2, 2]
        # cast view b's rays through those sub-pixel positions: unoccluded ones hit the same point
        dirs = np.concatenate([(uvb - vb.K[:2, 2]) / np.diag(vb.K)[:2], np.ones((len(uvb), 1))], 1)
        t, hit, _ = geo.cast(vb.cam2world[:3, 3], dirs @ vb.cam2world[:3, :3].T)
        # float32 depth storage limits the round trip; compare against the float32 depth itself
        visible = np.abs(t - pb[front, 2]) < 1e-5 * pb[front, 2]
        if visible.sum() < 10:
            continue
        back = (hit[visible] - va.cam2world[:3, 3]) @ va.cam2world[:3, :3]
        uva = back[:, :2] / back[:, 2:3] * np.diag(K)[:2] + K[:2, 2]
        err = np.abs(uva - np.stack([uu, vv], 1)[front][visible] - 0.5).max()
        assert err < 1e-3, err
        checked += 1
    assert checked >= 1


def test_deterministic_and_labelled():
    a = render_scene("indoor", n_views=2, size=(32, 48), seed=7)
    b = render_scene("indoor", n_views=2, size=(32, 48), seed=7)
    c = render_scene("indoor", n_views=2, size=(32, 48), seed=8)
    assert np.array_equal(a[1].image, b[1].image) and np.array_equal(a[1].depth, b[1].depth)
    assert not np.array_equal(a[0].image, c[0].image)
    v = render_scene("outdoor", n_views=1, size=(48, 64), seed=1)[0]
    assert (~v.valid).any() and (v.labels[~v.valid] == 0).all() and (v.depth[~v.valid] == 0).all()
    assert v["image"].dtype == np.uint8 and v["depth"].dtype == np.float32 and v["K"].shape == (3, 3)
    flat = render_scene(
        "object", n_views=1, size=(48, 64), seed=1, difficulty=Difficulty(texture_mix={"none": 1.0}, thin_structures=0)
    )[0]
    assert set(np.unique(flat.labels)) <= {3, 5}  # only textureless (and the table legs)


def test_light_dir_relights_the_same_geometry():
    from mono3r.data.synthetic import LIGHT_DIR

    usual = render_scene("indoor", n_views=1, size=(32, 48), seed=7)[0]
    same = render_scene("indoor", n_views=1, size=(32, 48), seed=7, light_dir=tuple(2 * x for x in LIGHT_DIR))[0]
    above = render_scene("indoor", n_views=1, size=(32, 48), seed=7, light_dir=(0, 0, 1))[0]
    assert np.array_equal(usual.image, same.image)  # only the direction counts
    assert not np.array_equal(usual.image, above.image)
    assert np.array_equal(usual.depth, above.depth) and np.array_equal(usual.labels, above.labels)
    with pytest.raises(ValueError, match="light_dir"):
        render_scene("indoor", n_views=1, size=(32, 48), seed=7, light_dir=(0, 0, 0))


def test_dataset_round_trip_and_pairs(tmp_path):
    write_dataset(tmp_path, scenes=2, views=3, kind="object", size=(48, 64), progress=False)
    ds = PairDataset(tmp_path, resolution=(32, 32), jitter=True)
    assert len(ds) > 0
    v1, v2 = ds[0]
    assert v1["img"].shape == (3, 32, 32) and v1["pts3d"].shape == (32, 32, 3)
    assert v1["camera_intrinsics"][0, 0] > 0 and v1["valid_mask"].any()
    # crop without rescale (48x48 out of 48x64): intrinsics must follow the crop exactly
    ds = PairDataset(tmp_path, resolution=(48, 48), scale_range=(1.0, 1.0), jitter=False)
    v1, v2 = ds[0]
    assert -1 <= v1["img"].min() and v1["img"].max() <= 1
    # the cropped intrinsics are right: world points of the crop reproject into the uncropped view
    from mono3r.data.dataset import load_view

    (scene, i), _ = ds.pairs[0]
    full = load_view(tmp_path / scene, i)
    pts = v1["pts3d"].numpy().reshape(-1, 3)[v1["valid_mask"].numpy().reshape(-1)]
    w2c = np.linalg.inv(full["cam2world"])
    cam = pts @ w2c[:3, :3].T + w2c[:3, 3]
    uv = cam[:, :2] / cam[:, 2:3] * np.diag(full["K"])[:2] + full["K"][:2, 2]
    frac = uv - np.floor(uv)
    assert np.abs(frac - 0.5).max() < 1e-3  # lands on pixel centres of the original image


def test_synth_cli(tmp_path, capsys):
    from mono3r.cli import main

    assert (
        main(
            [
                "synth",
                "--out",
                str(tmp_path),
                "--scenes",
                "1",
                "--views",
                "2",
                "--kind",
                "outdoor",
                "--height",
                "32",
                "--width",
                "48",
                "--quiet",
            ]
        )
        == 0
    )
    assert (tmp_path / "index.json").is_file() and (tmp_path / "scene_000000" / "depth" / "000001.png").is_file()
    assert "frames/s" in capsys.readouterr().out


def test_synth_texture_mix_makes_a_hard_surface_set(tmp_path, capsys):
    from mono3r.cli import main
    from mono3r.data.dataset import load_view

    def share(root, cls):
        labels = np.concatenate(
            [load_view(root / "scene_000000", k)["labels"].ravel() for k in range(2)]
            + [load_view(root / "scene_000001", k)["labels"].ravel() for k in range(2)]
        )
        return (labels == cls).mean()

    common = ["--scenes", "2", "--views", "2", "--kind", "indoor", "--height", "32", "--width", "48", "--quiet"]
    assert main(["synth", "--out", str(tmp_path / "plain"), *common]) == 0
    assert main(["synth", "--out", str(tmp_path / "hard"), "--texture-mix", "textureless", *common]) == 0
    # class 3 = textureless: the mix puts 0.6 of the surfaces there, the default 0.15
    assert share(tmp_path / "hard", 3) > share(tmp_path / "plain", 3) + 0.2
    assert main(["synth", "--out", str(tmp_path / "bad"), "--texture-mix", "smooth", *common]) == 2
    assert "--texture-mix 'smooth': expected one of balanced, textureless" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
