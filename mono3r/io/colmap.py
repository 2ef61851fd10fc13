"""COLMAP text-model reading (``cameras.txt``, ``images.txt``): the one parser for benchmark
loaders and for checking our own exports. COLMAP stores world-to-camera poses as
``(qw, qx, qy, qz, tx, ty, tz)`` with OpenCV axes and pixel centres at +0.5, like mono3r."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

_PINHOLE_LIKE = {"SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"}


def quat_to_rotmat(q_wxyz) -> np.ndarray:
    """Rotation matrix of a COLMAP ``(qw, qx, qy, qz)`` quaternion (normalised first)."""
    import roma  # imported here: it costs ~3 s at every command start

    w, x, y, z = np.asarray(q_wxyz, dtype=np.float64)
    q = torch.tensor([x, y, z, w], dtype=torch.float64)
    return roma.unitquat_to_rotmat(q / q.norm()).numpy()


def w2c_quaternion(cam2world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP's world-to-camera ``(qw, qx, qy, qz)`` (``qw >= 0``) and translation."""
    import roma

    R = np.asarray(cam2world, dtype=np.float64)[:3, :3].T
    t = -R @ np.asarray(cam2world, dtype=np.float64)[:3, 3]
    x, y, z, w = roma.rotmat_to_unitquat(torch.from_numpy(R.copy())).numpy()
    q = np.array([w, x, y, z])
    return (q if q[0] >= 0 else -q), t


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
