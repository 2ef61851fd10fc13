"""COLMAP text-model reading (``cameras.txt``, ``images.txt``): the one parser for benchmark
loaders and for checking our own exports. COLMAP stores world-to-camera poses as
``(qw, qx, qy, qz, tx, ty, tz)`` with OpenCV axes and pixel centres at +0.5, like mono3r."""

from __future__ import annotations

from pathlib import Path

import numpy as np

_PINHOLE_LIKE = {"SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"}


def quat_to_rotmat(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def read_cameras_txt(path) -> dict[int, dict]:
    """``camera_id -> {model, width, height, K (3x3)}``; distortion must be zero."""
    cams = {}
    for line in Path(path).read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        cid, model, w, h = int(parts[0]), parts[1], int(parts[2]), int(parts[3])
        p = [float(v) for v in parts[4:]]
        if model not in _PINHOLE_LIKE:
            raise ValueError(f"{path}: camera {cid} model {model} is not supported (need a pinhole model)")
        if model == "SIMPLE_PINHOLE" or model in ("SIMPLE_RADIAL", "RADIAL"):
            fx = fy = p[0]
            cx, cy, dist = p[1], p[2], p[3:]
        else:
            fx, fy, cx, cy, dist = p[0], p[1], p[2], p[3], p[4:]
        if any(abs(d) > 1e-9 for d in dist):
            raise ValueError(f"{path}: camera {cid} has lens distortion; use the undistorted images")
        cams[cid] = {"model": model, "width": w, "height": h, "K": np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])}
    return cams


def read_images_txt(path) -> list[dict]:
    """Registered images in file order: ``{id, name, camera_id, cam2world (4x4)}``."""
    lines = [ln for ln in Path(path).read_text().splitlines() if not ln.startswith("#")]
    out = []
    k = 0
    while k < len(lines):
        if not lines[k].strip():
            k += 1
            continue
        parts = lines[k].split()
        q, t = [float(v) for v in parts[1:5]], np.array([float(v) for v in parts[5:8]])
        R = quat_to_rotmat(q)
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = R.T, -R.T @ t
        out.append({"id": int(parts[0]), "camera_id": int(parts[8]), "name": " ".join(parts[9:]), "cam2world": c2w})
        k += 2  # the next line holds the 2D points
    return out
