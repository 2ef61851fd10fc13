"""Exports in the original photos' coordinates: the crop and resize undone, checked on photos
whose colours encode their own pixel positions."""

from __future__ import annotations

import json

import numpy as np
import PIL.Image
import pytest
from conftest import tiny_checkpoint_args

from mono3r.cli import main
from mono3r.io.images import load_images
from mono3r.io.scene import Scene


def _position_photo(path, w: int, h: int):
    """Red = x, green = y of each pixel (w, h <= 256), blue constant."""
    yy, xx = np.mgrid[0:h, 0:w]
    PIL.Image.fromarray(np.stack([xx, yy, np.full_like(xx, 128)], -1).astype(np.uint8)).save(path)
    return path


@pytest.mark.parametrize("size", [224, 64])
@pytest.mark.parametrize("wh", [(200, 150), (120, 250)])
def test_network_pixels_map_to_the_photo_pixels_they_show(tmp_path, size, wh):
    path = _position_photo(tmp_path / "p.png", *wh)
    (view,) = load_images([path], size=size)
    rgb = view.rgb.astype(np.float64)
    h, w = rgb.shape[:2]
    vv, uu = np.mgrid[0:h, 0:w]
    a = view.photo_from_network
    px = (uu + 0.5) * a[0, 0] + a[0, 2]
    py = (vv + 0.5) * a[1, 1] + a[1, 2]
    # a colour is the position of its pixel's centre minus 0.5; resampling ramps keeps them
    # (away from the borders, where the filters ring)
    inner = (px > 3) & (px < wh[0] - 3) & (py > 3) & (py < wh[1] - 3)
    assert inner.mean() > 0.5
    assert np.abs(rgb[..., 0] + 0.5 - px)[inner].max() < 1.5
    assert np.abs(rgb[..., 1] + 0.5 - py)[inner].max() < 1.5


def test_exported_cameras_project_points_into_the_original_photos(tmp_path, capsys):
    src = tmp_path / "photos"
    src.mkdir()
    for k in range(3):
        _position_photo(src / f"v{k}.png", 200 - 10 * k, 150)  # not 4:3, so 224 crops the sides
    out = tmp_path / "out"
    assert (
        main(
            [
                "reconstruct",
                str(src),
                *tiny_checkpoint_args(),
                "--out",
                str(out),
                "--quiet",
                "--size",
                "64",
                "--min-conf",
                "1",
                "--depth-photo-size",
            ]
        )
        == 0
    )
    assert "centre-cropped" in capsys.readouterr().out
    scene = Scene.load(out / "scene.npz")
    views = json.loads((out / "cameras.json").read_text())["views"]
    worst = 0.0
    for k, cam in enumerate(views):
        assert (cam["width"], cam["height"]) == (200 - 10 * k, 150)
        x0, y0, x1, y1 = cam["crop"]
        assert 0 <= x0 < x1 <= cam["width"] and 0 <= y0 < y1 <= cam["height"]
        # a reconstructed point, projected with the exported camera, lands on the photo pixel it came from
        # (any pixel off the camera plane: the tiny random models put some behind their camera)
        r, c = np.nonzero(np.abs(scene.depth[k]) > 1e-3 * np.abs(scene.depth[k]).max())
        world = scene.pts3d[k][r, c].astype(np.float64)
        w2c = np.linalg.inv(np.array(cam["cam2world"]))
        xyz = world @ w2c[:3, :3].T + w2c[:3, 3]
        uv = xyz @ np.array(cam["K"]).T
        uv = uv[:, :2] / uv[:, 2:]
        expect = scene.to_photo_pixels(k, np.stack([c + 0.5, r + 0.5], 1))
        # float32 world points: their rounding shows as f |X_world| eps / |z| pixels (large near the camera plane)
        rounding = 1e-6 * np.array(cam["K"])[0, 0] * np.linalg.norm(world, axis=1) / np.abs(xyz[:, 2])
        worst = max(worst, float((np.abs(uv - expect).max(1) - rounding).max()))
        # depth on the photo grid: the crop holds the network's depth, outside is 0
        d = np.asarray(PIL.Image.open(out / "depth" / f"v{k}_depth.png"))
        assert d.shape == (150, 200 - 10 * k)
        assert (d[:, : int(x0)] == 0).all() and (d[:, int(np.ceil(x1)) :] == 0).all()
    assert worst < 0.02
    # COLMAP's cameras are the photos'
    import pycolmap

    rec = pycolmap.Reconstruction(str(out / "colmap"))
    for im in rec.images.values():
        cam = rec.cameras[im.camera_id]
        k = int(im.name[1])
        assert (cam.width, cam.height) == (200 - 10 * k, 150)
        np.testing.assert_allclose(cam.calibration_matrix(), views[k]["K"], atol=1e-9)
