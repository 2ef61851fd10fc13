"""Readers for the preprocessed training sets as DUSt3R's preprocessing scripts write them.

Each reader returns a :class:`Layout`: the list of training pairs and a function that loads
one view as ``{image (H,W,3) uint8, depth (H,W) metres, valid, K (3x3 px), cam2world (4x4)}``
(OpenCV cameras, as the preprocessed data already are). :class:`~mono3r.data.dataset.ViewPairDataset`
turns a layout into training pairs with crops, rescales and colour jitter.

Layouts (files under ROOT):
- ``co3d``: ``selected_seqs_{split}.json``; ``<cat>/<seq>/images/frame{:06d}.jpg`` and ``.npz``
  (``camera_pose``, ``camera_intrinsics``, ``maximum_depth``); ``depths/frame{:06d}.jpg.geometric.png``
  (uint16, times ``maximum_depth / 65535``); ``masks/frame{:06d}.png``. Pairs: frames 5, 10, ..., 30 apart.
- ``scannetpp``: ``all_metadata.npz`` (scenes, sceneids, images, intrinsics, trajectories, pairs);
  ``<scene>/images/<name>.jpg``, ``<scene>/depth/<name>.png`` (uint16 mm).
- ``arkitscenes``: ``<Training|Test>/all_metadata.npz`` (same keys); ``<scene>/vga_wide/<name>.jpg``,
  ``<scene>/lowres_depth/<name>.png`` (uint16 mm).
- ``blendedmvs``: ``blendedmvs_pairs.npy`` (seq_high, seq_low, img1, img2, score);
  ``<%08x%016x>/<%08d>.jpg``, ``.exr`` depth, ``.npz`` (``intrinsics``, ``R_cam2world``, ``t_cam2world``).
- ``megadepth``: ``all_metadata.npz`` (scenes "scene subscene", images, pairs (scene_id, im1_id, im2_id,
  score)); ``<scene>/<subscene>/<img>.jpg``, ``.exr``, ``.npz`` (``intrinsics``, ``cam2world``).
- ``waymo``: ``waymo_pairs.npz`` (scenes, frames, pairs (scene, img1, img2)); ``<scene>/<frame>.jpg``,
  ``.exr``, ``.npz``.
- ``staticthings3d``: ``staticthings_pairs.npy`` (scene, seq, cam1, im1, cam2, im2);
  ``TRAIN/<scene>/<seq:04d>/<left|right>/<num:04d>_clean.jpg`` (or ``_final``), ``.exr``, ``.npz``.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import PIL.Image


@dataclass
class Layout:
    name: str
    pairs: list[tuple]
    load: Callable[[object], dict]


def read_exr_depth(path) -> np.ndarray:
    """Depth from an EXR file (the ``Y`` channel, or the first channel), float64."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such depth file")
    with OpenEXR.File(str(path)) as f:  # channel data is only valid while the file is open
        ch = f.channels()
        if not ch:
            raise ValueError(f"{path}: EXR file has no channels")
        key = "Y" if "Y" in ch else ("R" if "R" in ch else next(iter(ch)))
        px = np.array(ch[key].pixels, dtype=np.float64)
    return px[..., 0] if px.ndim == 3 else px


def write_exr_depth(path, depth: np.ndarray) -> None:
    import OpenEXR

    from ..checkpoints.state_dict import atomic_write

    header = {"type": OpenEXR.scanlineimage, "compression": OpenEXR.ZIP_COMPRESSION}
    atomic_write(path, lambda t: OpenEXR.File(header, {"Y": np.asarray(depth, dtype=np.float32)}).write(t))


def _rgb(path) -> np.ndarray:
    return np.asarray(PIL.Image.open(path).convert("RGB"))


def _view(image, depth, K, c2w) -> dict:
    depth = np.where(np.isfinite(depth), depth, 0.0)
    return {
        "image": image,
        "depth": depth.astype(np.float32),
        "valid": depth > 0,
        "labels": None,
        "K": np.asarray(K, dtype=np.float64),
        "cam2world": np.asarray(c2w, dtype=np.float64),
    }


def co3d(root, split: str = "train", mask_bg: bool = True) -> Layout:
    root = Path(root)
    seqs = json.loads((root / f"selected_seqs_{split}.json").read_text())
    pairs = []
    for cat, per in seqs.items():
        for seq, frames in per.items():
            n = len(frames)
            for i, j in itertools.combinations(range(n), 2):
                if 0 < j - i <= 30 and (j - i) % 5 == 0:
                    pairs.append(((cat, seq, frames[i]), (cat, seq, frames[j])))

    def load(key):
        cat, seq, f = key
        d = root / cat / seq
        meta = np.load(d / "images" / f"frame{f:06d}.npz")
        raw = np.asarray(PIL.Image.open(d / "depths" / f"frame{f:06d}.jpg.geometric.png")).astype(np.float64)
        depth = raw / 65535 * np.nan_to_num(float(meta["maximum_depth"]))
        if mask_bg:
            depth *= np.asarray(PIL.Image.open(d / "masks" / f"frame{f:06d}.png").convert("L")) / 255.0 > 0.1
        return _view(_rgb(d / "images" / f"frame{f:06d}.jpg"), depth, meta["camera_intrinsics"], meta["camera_pose"])

    return Layout("co3d", pairs, load)


def _metadata_layout(name, meta_path: Path, image_dir: str, depth_dir: str, image_name):
    with np.load(meta_path) as m:
        scenes, sceneids, images = m["scenes"], m["sceneids"], m["images"]
        intr, traj, pairs = m["intrinsics"], m["trajectories"], m["pairs"][:, :2].astype(int)
    base = meta_path.parent

    def load(idx):
        d = base / str(scenes[sceneids[idx]])
        depth = np.asarray(PIL.Image.open(d / depth_dir / image_name(str(images[idx]), "depth"))).astype(np.float64)
        return _view(_rgb(d / image_dir / image_name(str(images[idx]), "rgb")), depth / 1000, intr[idx], traj[idx])

    return Layout(name, [tuple(p) for p in pairs], load)


def scannetpp(root) -> Layout:
    return _metadata_layout(
        "scannetpp",
        Path(root) / "all_metadata.npz",
        "images",
        "depth",
        lambda b, kind: b + (".jpg" if kind == "rgb" else ".png"),
    )


def arkitscenes(root, split: str = "train") -> Layout:
    sub = {"train": "Training", "test": "Test"}[split]
    return _metadata_layout(
        "arkitscenes",
        Path(root) / sub / "all_metadata.npz",
        "vga_wide",
        "lowres_depth",
        lambda b, kind: b.replace(".png", ".jpg") if kind == "rgb" else b,
    )


def blendedmvs(root, split: str | None = None) -> Layout:
    root = Path(root)
    pairs = np.load(root / "blendedmvs_pairs.npy")
    if split == "train":
        pairs = pairs[(pairs["seq_low"] % 10) > 0]
    elif split == "val":
        pairs = pairs[(pairs["seq_low"] % 10) == 0]
    keys = [
        (
            (int(p["seq_high"]), int(p["seq_low"]), int(p["img1"])),
            (int(p["seq_high"]), int(p["seq_low"]), int(p["img2"])),
        )
        for p in pairs
    ]

    def load(key):
        sh, sl, im = key
        d = root / f"{sh:08x}{sl:016x}"
        cam = np.load(d / f"{im:08d}.npz")
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = cam["R_cam2world"], cam["t_cam2world"]
        return _view(_rgb(d / f"{im:08d}.jpg"), read_exr_depth(d / f"{im:08d}.exr"), cam["intrinsics"], c2w)

    return Layout("blendedmvs", keys, load)


def _exr_view(d: Path, stem: str) -> dict:
    cam = np.load(d / f"{stem}.npz")
    return _view(_rgb(d / f"{stem}.jpg"), read_exr_depth(d / f"{stem}.exr"), cam["intrinsics"], cam["cam2world"])


def megadepth(root) -> Layout:
    root = Path(root)
    with np.load(root / "all_metadata.npz") as m:
        scenes, images, pairs = m["scenes"], m["images"], m["pairs"]
    keys = [((int(p["scene_id"]), int(p["im1_id"])), (int(p["scene_id"]), int(p["im2_id"]))) for p in pairs]

    def load(key):
        scene, sub = str(scenes[key[0]]).split()
        return _exr_view(root / scene / sub, str(images[key[1]]))

    return Layout("megadepth", keys, load)


def waymo(root) -> Layout:
    root = Path(root)
    with np.load(root / "waymo_pairs.npz") as m:
        scenes, frames, pairs = m["scenes"], m["frames"], m["pairs"]
    keys = [((int(s), int(a)), (int(s), int(b))) for s, a, b in pairs]
    return Layout("waymo", keys, lambda key: _exr_view(root / str(scenes[key[0]]), str(frames[key[1]])))


def staticthings3d(root, mask_bg: bool = True, final: bool = False) -> Layout:
    root = Path(root)
    pairs = np.load(root / "staticthings_pairs.npy")
    cams = {b"l": "left", b"r": "right"}
    keys = []
    for p in pairs:
        scene = p["scene"].decode("ascii") if isinstance(p["scene"], bytes) else str(p["scene"])
        seq = int(p["seq"])
        keys.append(((scene, seq, cams[p["cam1"]], int(p["im1"])), (scene, seq, cams[p["cam2"]], int(p["im2"]))))

    def load(key):
        scene, seq, cam, im = key
        d = root / "TRAIN" / scene / f"{seq:04d}" / cam
        num = f"{im:04d}"
        meta = np.load(d / f"{num}.npz")
        depth = read_exr_depth(d / f"{num}.exr")
        if mask_bg:
            depth[depth > 200] = 0  # the far background plane
        image = _rgb(d / f"{num}_{'final' if final else 'clean'}.jpg")
        return _view(image, depth, meta["intrinsics"], meta["cam2world"])

    return Layout("staticthings3d", keys, load)


LAYOUTS = {
    "co3d": co3d,
    "scannetpp": scannetpp,
    "arkitscenes": arkitscenes,
    "blendedmvs": blendedmvs,
    "megadepth": megadepth,
    "waymo": waymo,
    "staticthings3d": staticthings3d,
}
