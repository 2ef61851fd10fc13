"""Benchmark datasets as sequences of frames in one convention.

Every loader yields :class:`Sequence` objects whose frames load as RGB uint8, depth (metres),
valid mask, intrinsics ``K`` in pixels (pixel centres at +0.5) and camera-to-world poses with
OpenCV axes. Writers turn synthetic scenes into each official layout (used by the tests, and
handy to check a pipeline end to end without the real data).

Layouts (what the loaders expect under ``--root``):
- **7Scenes** (original / SimpleRecon layout): ``<scene>/seq-XX/frame-NNNNNN.color.png``,
  ``.depth.png`` (uint16 millimetres, 65535 = invalid), ``.pose.txt`` (4x4 camera-to-world).
  Kinect intrinsics fx = fy = 585, principal point (320, 240) unless given.
  Get it from Microsoft Research ("RGB-D Dataset 7-Scenes").
- **NRGBD** (Neural RGB-D Surface Reconstruction): ``<scene>/images/img{k}.png``,
  ``<scene>/depth/depth{k}.png`` (uint16 millimetres, 0 = invalid), ``<scene>/poses.txt``
  (4 rows per frame, **OpenGL** camera-to-world; converted to OpenCV here), ``<scene>/focal.txt``.
- **synthetic**: rendered on the fly by :mod:`mono3r.data.synthetic` with textureless,
  repetitive and thin-structure difficulty, so the table can be produced on any machine.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import PIL.Image

from ..checkpoints.state_dict import atomic_write

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class Frame:
    name: str
    load: Callable[[], dict]  # -> {"image", "depth", "valid", "K", "cam2world"}


@dataclass
class Sequence:
    name: str
    frames: list[Frame]
    units: str = "m"


def sample_frames(n_total: int, n: int, seed: int, name: str) -> list[int]:
    """``n`` sorted frame ids, fixed by ``seed`` and the sequence name (recorded by the runner)."""
    if n_total < n:
        return list(range(n_total))
    rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
    return sorted(int(i) for i in rng.choice(n_total, n, replace=False))


def _png16(path: Path) -> np.ndarray:
    return np.asarray(PIL.Image.open(path)).astype(np.float64)


# --------------------------------------------------------------------------------- 7Scenes
KINECT_K = np.array([[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])


def load_7scenes(root, intrinsics: np.ndarray | None = None) -> list[Sequence]:
    root = Path(root)
    K = KINECT_K if intrinsics is None else np.asarray(intrinsics, dtype=np.float64)
    seqs = []
    for seq_dir in sorted(p for p in root.glob("*/seq-*") if p.is_dir()):
        colors = sorted(seq_dir.glob("frame-*.color.png"))
        frames = []
        for c in colors:
            stem = c.name[: -len(".color.png")]

            def load(c=c, stem=stem, d=seq_dir):
                depth = _png16(d / f"{stem}.depth.png")
                valid = (depth > 0) & (depth < 65535)
                return {
                    "image": np.asarray(PIL.Image.open(c).convert("RGB")),
                    "depth": np.where(valid, depth / 1000, 0),
                    "valid": valid,
                    "K": K.copy(),
                    "cam2world": np.loadtxt(d / f"{stem}.pose.txt").reshape(4, 4),
                }

            frames.append(Frame(stem, load))
        if frames:
            seqs.append(Sequence(f"{seq_dir.parent.name}/{seq_dir.name}", frames))
    if not seqs:
        raise FileNotFoundError(f"{root}: no 7Scenes sequences (expected <scene>/seq-XX/frame-*.color.png)")
    return seqs


def write_7scenes(views, root, scene: str, seq: str) -> Path:
    """Write synthetic views (rendered with Kinect-like intrinsics) in the 7Scenes layout."""
    d = Path(root) / scene / seq
    d.mkdir(parents=True, exist_ok=True)
    for k, v in enumerate(views):
        stem = f"frame-{k:06d}"
        depth = np.where(v.valid, np.round(v.depth * 1000), 65535).clip(0, 65535).astype(np.uint16)
        atomic_write(d / f"{stem}.color.png", lambda t, v=v: PIL.Image.fromarray(v.image).save(t, format="PNG"))
        atomic_write(d / f"{stem}.depth.png", lambda t, a=depth: PIL.Image.fromarray(a).save(t, format="PNG"))
        atomic_write(d / f"{stem}.pose.txt", lambda t, v=v: np.savetxt(t, v.cam2world))
    return d


# --------------------------------------------------------------------------------- NRGBD
def load_nrgbd(root) -> list[Sequence]:
    root = Path(root)
    seqs = []
    for scene in sorted(p for p in root.iterdir() if (p / "poses.txt").is_file()):
        poses = np.loadtxt(scene / "poses.txt").reshape(-1, 4, 4)
        focal = float(np.loadtxt(scene / "focal.txt"))
        frames = []
        for k in range(len(poses)):
            if not np.isfinite(poses[k]).all():
                continue  # NRGBD marks frames without a pose with nan

            def load(k=k, scene=scene, focal=focal, poses=poses):
                img = np.asarray(PIL.Image.open(scene / "images" / f"img{k}.png").convert("RGB"))
                h, w = img.shape[:2]
                depth = _png16(scene / "depth" / f"depth{k}.png") / 1000
                K = np.array([[focal, 0, w / 2], [0, focal, h / 2], [0, 0, 1]])
                return {"image": img, "depth": depth, "valid": depth > 0, "K": K, "cam2world": poses[k] @ GL_TO_CV}

            frames.append(Frame(f"img{k}", load))
        seqs.append(Sequence(scene.name, frames))
    if not seqs:
        raise FileNotFoundError(f"{root}: no NRGBD scenes (expected <scene>/poses.txt, images/, depth/, focal.txt)")
    return seqs


def write_nrgbd(views, root, scene: str) -> Path:
    d = Path(root) / scene
    (d / "images").mkdir(parents=True, exist_ok=True)
    (d / "depth").mkdir(parents=True, exist_ok=True)
    for k, v in enumerate(views):
        depth = np.where(v.valid, np.round(v.depth * 1000), 0).clip(0, 65535).astype(np.uint16)
        atomic_write(d / "images" / f"img{k}.png", lambda t, v=v: PIL.Image.fromarray(v.image).save(t, format="PNG"))
        atomic_write(d / "depth" / f"depth{k}.png", lambda t, a=depth: PIL.Image.fromarray(a).save(t, format="PNG"))
    poses = np.concatenate([v.cam2world @ GL_TO_CV for v in views])
    atomic_write(d / "poses.txt", lambda t: np.savetxt(t, poses))
    atomic_write(d / "focal.txt", lambda t: np.savetxt(t, [views[0].K[0, 0]]))
    return d


# --------------------------------------------------------------------------------- synthetic
SYNTHETIC_SEQUENCES = [
    ("indoor-textureless", "indoor", {"none": 0.8, "weak": 0.2}),
    ("indoor-repetitive", "indoor", {"repetitive": 0.8, "rich": 0.2}),
    ("object-thin", "object", {"rich": 0.5, "none": 0.5}),
    ("outdoor", "outdoor", {"rich": 0.4, "weak": 0.3, "repetitive": 0.3}),
]


def load_synthetic(
    root=None, n_sequences: int | None = None, n_frames: int = 10, size=(224, 224), seed: int = 0
) -> list[Sequence]:
    """Synthetic sequences (``root`` unused): textureless, repetitive, thin-structure, outdoor."""
    from ..data.synthetic import Difficulty, render_scene

    out = []
    for k, (name, kind, mix) in enumerate(SYNTHETIC_SEQUENCES[: n_sequences or len(SYNTHETIC_SEQUENCES)]):
        diff = Difficulty(texture_mix=mix, thin_structures=3 if "thin" in name else 1)
        views = render_scene(kind, n_views=n_frames, size=size, seed=seed + k, difficulty=diff)
        frames = [
            Frame(
                f"{i:03d}",
                (
                    lambda v=v: {
                        "image": v.image,
                        "depth": v.depth.astype(np.float64),
                        "valid": v.valid,
                        "K": v.K,
                        "cam2world": v.cam2world,
                    }
                ),
            )
            for i, v in enumerate(views)
        ]
        out.append(Sequence(name, frames))
    return out


LOADERS = {"synthetic": load_synthetic, "7scenes": load_7scenes, "nrgbd": load_nrgbd}
