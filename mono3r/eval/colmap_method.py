"""COLMAP as the classical anchor of ``mono3r eval --methods colmap`` (pycolmap: SIFT features,
exhaustive matching, incremental mapping), on the very frames the learnt methods see."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import PIL.Image


def colmap_reconstruct(images: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``images (V, H, W, 3)`` uint8 -> ``(cam2world (V, 4, 4), registered (V,) bool, points (N, 3))``
    from the largest model COLMAP builds (one camera shared by the frames, its intrinsics
    estimated). Unregistered views get the identity pose and ``registered`` False."""
    import pycolmap

    pycolmap.logging.minloglevel = 2  # errors only: COLMAP logs every stage of every run
    v = len(images)
    c2w = np.tile(np.eye(4), (v, 1, 1))
    registered = np.zeros(v, bool)
    with tempfile.TemporaryDirectory(prefix="mono3r-colmap-") as d:
        d = Path(d)
        (d / "images").mkdir()
        names = [f"{k:03d}.png" for k in range(v)]
        for name, img in zip(names, images):
            PIL.Image.fromarray(img).save(d / "images" / name)
        db = d / "database.db"
        pycolmap.extract_features(db, d / "images", camera_mode=pycolmap.CameraMode.SINGLE, device=pycolmap.Device.cpu)
        pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
        (d / "sparse").mkdir()
        models = pycolmap.incremental_mapping(db, d / "images", d / "sparse")
        if not models:
            return c2w, registered, np.zeros((0, 3))
        rec = max(models.values(), key=lambda r: r.num_reg_images())
        for image in rec.images.values():
            if not image.has_pose:
                continue
            k = names.index(image.name)
            w2c = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
            m = np.eye(4)
            m[:3, :4] = w2c.matrix()
            c2w[k] = np.linalg.inv(m)
            registered[k] = True
        points = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
    return c2w, registered, points
