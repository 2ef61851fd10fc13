"""COLMAP text-model reading (``cameras.txt``, ``images.txt``): the one parser for benchmark
loaders and for checking our own exports. COLMAP stores world-to-camera poses as
``(qw, qx, qy, qz, tx, ty, tz)`` with OpenCV axes and pixel centres at +0.5, like mono3r."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import torch

from ..checkpoints.state_dict import atomic_write

# COLMAP's camera models: name -> (model id in the binary files, number of parameters).
CAMERA_MODELS = {
    "SIMPLE_PINHOLE": (0, 3),
    "PINHOLE": (1, 4),
    "SIMPLE_RADIAL": (2, 4),
    "RADIAL": (3, 5),
    "OPENCV": (4, 8),
    "OPENCV_FISHEYE": (5, 8),
    "FULL_OPENCV": (6, 12),
    "FOV": (7, 5),
    "SIMPLE_RADIAL_FISHEYE": (8, 4),
    "RADIAL_FISHEYE": (9, 5),
    "THIN_PRISM_FISHEYE": (10, 12),
}
_MODEL_BY_ID = {mid: name for name, (mid, _) in CAMERA_MODELS.items()}
# Models whose parameters start with the focal(s) and principal point and whose remaining
# parameters are lens distortion: these are a pinhole camera when the distortion is zero.
_PINHOLE_LIKE = {"SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"}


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


def camera_intrinsics(path, cid: int, model: str, params) -> np.ndarray:
    """The 3x3 ``K`` of a COLMAP camera; a model with non-zero lens distortion (or a fisheye or
    FOV model) is refused by name, since mono3r's cameras are pinholes."""
    p = [float(v) for v in params]
    if model not in CAMERA_MODELS:
        raise ValueError(f"{path}: camera {cid} has unknown camera model {model!r}")
    if len(p) != CAMERA_MODELS[model][1]:
        raise ValueError(f"{path}: camera {cid} model {model} needs {CAMERA_MODELS[model][1]} parameters, got {len(p)}")
    if model not in _PINHOLE_LIKE:
        raise ValueError(
            f"{path}: camera {cid} model {model} is not a pinhole model; undistort the images first "
            "(colmap image_undistorter)"
        )
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy, dist = p[1], p[2], p[3:]
    else:
        fx, fy, cx, cy, dist = p[0], p[1], p[2], p[3], p[4:]
    if any(abs(d) > 1e-9 for d in dist):
        coeffs = ", ".join(f"{d:g}" for d in dist)
        raise ValueError(
            f"{path}: camera {cid}: camera model {model} with lens distortion ({coeffs}); "
            "use the undistorted images and model (colmap image_undistorter)"
        )
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def read_cameras_txt(path) -> dict[int, dict]:
    """``camera_id -> {model, width, height, K (3x3)}``; distortion must be zero."""
    cams = {}
    for line in Path(path).read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        cid, model, w, h = int(parts[0]), parts[1], int(parts[2]), int(parts[3])
        K = camera_intrinsics(path, cid, model, parts[4:])
        cams[cid] = {"model": model, "width": w, "height": h, "K": K}
    return cams


def _c2w_from_colmap(q, t) -> np.ndarray:
    R = quat_to_rotmat(q)
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = R.T, -R.T @ np.asarray(t, dtype=np.float64)
    return c2w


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
        c2w = _c2w_from_colmap([float(v) for v in parts[1:5]], [float(v) for v in parts[5:8]])
        out.append({"id": int(parts[0]), "camera_id": int(parts[8]), "name": " ".join(parts[9:]), "cam2world": c2w})
        k += 2  # the next line holds the 2D points
    return out


# ----------------------------------------------------------------------------- binary model
# Little-endian throughout. cameras.bin: u64 count, then per camera i32 id, i32 model id,
# u64 width, u64 height, f64 params[n(model)]. images.bin: u64 count, then per image i32 id,
# f64 qw qx qy qz tx ty tz, i32 camera id, the name NUL-terminated, u64 number of 2D points and
# that many (f64 x, f64 y, i64 point3D id).
_POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])


class _Reader:
    def __init__(self, path):
        self.path, self.data, self.pos = path, Path(path).read_bytes(), 0

    def take(self, fmt: str):
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise ValueError(f"{self.path}: truncated COLMAP binary file at byte {self.pos}")
        vals = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return vals

    def cstring(self) -> str:
        end = self.data.find(b"\x00", self.pos)
        if end < 0:
            raise ValueError(f"{self.path}: truncated COLMAP binary file (an image name has no end)")
        s = self.data[self.pos : end].decode("utf-8")
        self.pos = end + 1
        return s


def read_cameras_bin(path) -> dict[int, dict]:
    """``cameras.bin`` as :func:`read_cameras_txt` reads ``cameras.txt``."""
    r = _Reader(path)
    (n,) = r.take("<Q")
    cams = {}
    for _ in range(n):
        cid, mid, w, h = r.take("<iiQQ")
        if mid not in _MODEL_BY_ID:
            raise ValueError(f"{path}: camera {cid} has unknown camera model id {mid}")
        model = _MODEL_BY_ID[mid]
        params = r.take(f"<{CAMERA_MODELS[model][1]}d")
        cams[cid] = {"model": model, "width": w, "height": h, "K": camera_intrinsics(path, cid, model, params)}
    return cams


def read_images_bin(path) -> list[dict]:
    """``images.bin`` as :func:`read_images_txt` reads ``images.txt`` (names kept whole)."""
    r = _Reader(path)
    (n,) = r.take("<Q")
    out = []
    for _ in range(n):
        iid, *qt, cid = r.take("<i7di")
        name = r.cstring()
        (n2d,) = r.take("<Q")
        r.pos += n2d * _POINT2D.itemsize
        if r.pos > len(r.data):
            raise ValueError(f"{path}: truncated COLMAP binary file in the 2D points of image {iid}")
        out.append({"id": iid, "camera_id": cid, "name": name, "cam2world": _c2w_from_colmap(qt[:4], qt[4:])})
    return out


def read_model(folder) -> tuple[dict[int, dict], list[dict]]:
    """``(cameras, images)`` of a COLMAP sparse model folder: the binary files where present,
    else the text files."""
    folder = Path(folder)
    if (folder / "cameras.bin").is_file() and (folder / "images.bin").is_file():
        return read_cameras_bin(folder / "cameras.bin"), read_images_bin(folder / "images.bin")
    if (folder / "cameras.txt").is_file() and (folder / "images.txt").is_file():
        return read_cameras_txt(folder / "cameras.txt"), read_images_txt(folder / "images.txt")
    raise FileNotFoundError(
        f"{folder}: no COLMAP model (expected cameras.bin + images.bin, or cameras.txt + images.txt)"
    )


def has_model(folder) -> bool:
    folder = Path(folder)
    return any((folder / f"cameras.{e}").is_file() and (folder / f"images.{e}").is_file() for e in ("bin", "txt"))


def write_cameras_bin(path, cams) -> None:
    """``cams``: ``[(camera_id, model name, width, height, params)]``, written atomically."""

    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(struct.pack("<Q", len(cams)))
            for cid, model, w, h, params in cams:
                mid, n = CAMERA_MODELS[model]
                if len(params) != n:
                    raise ValueError(f"camera {cid}: model {model} takes {n} parameters, got {len(params)}")
                f.write(struct.pack(f"<iiQQ{n}d", cid, mid, w, h, *params))

    atomic_write(path, write)


def write_images_bin(path, images) -> None:
    """``images``: ``[(image_id, q_wxyz, t, camera_id, name, points2d (P,2), point3d_ids (P,))]``,
    written atomically."""

    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(struct.pack("<Q", len(images)))
            for iid, q, t, cid, name, pts2d, pids in images:
                f.write(struct.pack("<i7di", iid, *q, *t, cid))
                f.write(name.encode("utf-8") + b"\x00")
                pts2d = np.asarray(pts2d, dtype=np.float64).reshape(-1, 2)
                f.write(struct.pack("<Q", len(pts2d)))
                rec = np.empty(len(pts2d), dtype=_POINT2D)
                rec["x"], rec["y"], rec["id"] = pts2d[:, 0], pts2d[:, 1], np.asarray(pids).reshape(-1)
                f.write(rec.tobytes())

    atomic_write(path, write)
