"""Benchmark datasets as sequences of frames in one convention.

Every loader yields :class:`Sequence` objects whose frames load as RGB uint8, depth (metres),
valid mask, intrinsics ``K`` in pixels (pixel centres at +0.5) and camera-to-world poses with
OpenCV axes. Writers turn synthetic scenes into each official layout (used by the tests, and
handy to check a pipeline end to end without the real data).

Layouts (what the loaders expect under ``--root``):
- **7Scenes** (the release, as Spann3R / CUT3R evaluate it): ``<scene>/TestSplit.txt`` (lines
  ``sequenceN``: only those sequences are read), ``<scene>/seq-XX/frame-NNNNNN.color.png``,
  ``.depth.proj.png`` (uint16 millimetres registered to the RGB camera, 65535 = invalid),
  ``.pose.txt`` (4x4 camera-to-world). Intrinsics of the RGB camera: fx = fy = 525, principal
  point (320, 240). Depth outside (1 mm, 10 m] is dropped. Without ``.depth.proj.png`` the raw
  ``.depth.png`` (depth camera, not registered) is read with fx = fy = 585, with a warning.
  Get it from Microsoft Research ("RGB-D Dataset 7-Scenes").
- **NRGBD** (Neural RGB-D Surface Reconstruction): ``<scene>/images/img{k}.png``,
  ``<scene>/depth/depth{k}.png`` (uint16 millimetres, 0 = invalid; above 10 m dropped),
  ``<scene>/poses.txt`` (4 rows per frame, **OpenGL** camera-to-world; converted to OpenCV here),
  ``<scene>/focal.txt``.
- **DTU** (the layout the paper's protocol reads; millimetres, as the field reports it):
  ``scan{N}/images/{k:08d}.png|jpg``, ``scan{N}/cams/{k:08d}_cam.txt`` (MVSNet camera file:
  ``extrinsic`` + 4x4 world-to-camera, ``intrinsic`` + 3x3), ``scan{N}/depths/{k:08d}.npy``
  (float depth, mm, 0 = invalid; MVSNet's ``.pfm`` is read too) and
  ``scan{N}/binary_masks/{k:08d}.png`` (object mask: > 0.5 after /255, then eroded by a
  10 x 10 square as the reference protocol does; ``masks/`` is accepted as well). The 22 test
  scans are used when present. Every view is a frame: the runner draws its 10 with the seed.
- **ETH3D** (high-res multi-view, undistorted DSLR): ``<scene>/images/dslr_images_undistorted/*.JPG``,
  ``<scene>/dslr_calibration_undistorted/{cameras,images}.txt`` (COLMAP text) and
  ``<scene>/ground_truth_depth/dslr_images/<name>`` (raw little-endian float32, H x W, metres;
  0 or inf = invalid).
- **Tanks & Temples**: ``<scene>/images/*.jpg`` and a COLMAP model in ``<scene>/sparse/0`` or
  ``<scene>/sparse`` (binary ``.bin`` or text ``.txt``). Cameras with lens distortion are refused
  by model name and coefficients (use the undistorted release). No per-frame depth: pose
  metrics only.
- **synthetic**: rendered on the fly by :mod:`mono3r.data.synthetic` with textureless,
  repetitive and thin-structure difficulty, so the table can be produced on any machine.
"""

from __future__ import annotations

import re
import warnings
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
# The RGB camera (what depth.proj.png is registered to) and the depth camera (raw depth.png).
SEVENSCENES_RGB_K = np.array([[525.0, 0, 320.0], [0, 525.0, 240.0], [0, 0, 1]])
KINECT_K = np.array([[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])
SEVENSCENES_MAX_DEPTH = 10.0  # metres
SEVENSCENES_MIN_DEPTH = 1e-3


def _7scenes_split(scene_dir: Path) -> set[str] | None:
    """Sequence folder names listed in ``TestSplit.txt`` (``sequence2`` -> ``seq-02``), or None
    when the scene has no split file."""
    split = scene_dir / "TestSplit.txt"
    if not split.is_file():
        return None
    names = set()
    for line in split.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        m = re.fullmatch(r"sequence(\d+)", line)
        if m is None:
            raise ValueError(f"{split}: line {line!r}: expected 'sequenceN'")
        names.add(f"seq-{int(m.group(1)):02d}")
    return names


def _7scenes_depth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    depth = _png16(path)
    metres = depth / 1000
    valid = (depth < 65535) & (metres > SEVENSCENES_MIN_DEPTH) & (metres <= SEVENSCENES_MAX_DEPTH)
    return np.where(valid, metres, 0), valid


def load_7scenes(root, intrinsics: np.ndarray | None = None) -> list[Sequence]:
    """The test sequences of each scene (all sequences where a scene has no ``TestSplit.txt``)."""
    root = Path(root)
    seqs = []
    for scene_dir in sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []:
        split = _7scenes_split(scene_dir)
        seq_dirs = sorted(p for p in scene_dir.glob("seq-*") if p.is_dir())
        if split is None and seq_dirs:
            warnings.warn(f"{scene_dir}: no TestSplit.txt; every sequence is evaluated", stacklevel=2)
        for seq_dir in seq_dirs:
            if split is not None and seq_dir.name not in split:
                continue
            colors = sorted(seq_dir.glob("frame-*.color.png"))
            if not colors:
                continue
            projected = (seq_dir / (colors[0].name[: -len(".color.png")] + ".depth.proj.png")).is_file()
            if intrinsics is not None:
                K = np.asarray(intrinsics, dtype=np.float64)
            else:
                K = SEVENSCENES_RGB_K if projected else KINECT_K
            if not projected:
                warnings.warn(
                    f"{seq_dir}: no depth.proj.png (depth registered to the RGB camera); reading the raw "
                    "depth.png with the depth camera's intrinsics (fx = fy = 585), which is not the protocol",
                    stacklevel=2,
                )
            suffix = ".depth.proj.png" if projected else ".depth.png"
            frames = []
            for c in colors:
                stem = c.name[: -len(".color.png")]

                def load(c=c, stem=stem, d=seq_dir, suffix=suffix, K=K):
                    depth, valid = _7scenes_depth(d / f"{stem}{suffix}")
                    return {
                        "image": np.asarray(PIL.Image.open(c).convert("RGB")),
                        "depth": depth,
                        "valid": valid,
                        "K": K.copy(),
                        "cam2world": np.loadtxt(d / f"{stem}.pose.txt").reshape(4, 4),
                    }

                frames.append(Frame(stem, load))
            seqs.append(Sequence(f"{scene_dir.name}/{seq_dir.name}", frames))
    if not seqs:
        raise FileNotFoundError(
            f"{root}: no 7Scenes test sequences (expected <scene>/TestSplit.txt and <scene>/seq-XX/frame-*.color.png)"
        )
    return seqs


def write_7scenes(views, root, scene: str, seq: str, test: bool = True, projected: bool = True) -> Path:
    """Write synthetic views in the 7Scenes layout; ``seq`` (``seq-XX``) is added to the scene's
    ``TestSplit.txt`` (``test``) or ``TrainSplit.txt``; depth goes to ``.depth.proj.png``
    (``projected``, views rendered with :data:`SEVENSCENES_RGB_K`) or the raw ``.depth.png``."""
    d = Path(root) / scene / seq
    d.mkdir(parents=True, exist_ok=True)
    for k, v in enumerate(views):
        stem = f"frame-{k:06d}"
        depth = np.where(v.valid, np.round(v.depth * 1000), 65535).clip(0, 65535).astype(np.uint16)
        suffix = ".depth.proj.png" if projected else ".depth.png"
        atomic_write(d / f"{stem}.color.png", lambda t, v=v: PIL.Image.fromarray(v.image).save(t, format="PNG"))
        atomic_write(d / f"{stem}{suffix}", lambda t, a=depth: PIL.Image.fromarray(a).save(t, format="PNG"))
        atomic_write(d / f"{stem}.pose.txt", lambda t, v=v: np.savetxt(t, v.cam2world))
    split = Path(root) / scene / ("TestSplit.txt" if test else "TrainSplit.txt")
    lines = split.read_text().split() if split.is_file() else []
    entry = f"sequence{int(seq.split('-')[1])}"
    if entry not in lines:
        atomic_write(split, lambda t: Path(t).write_text("\n".join([*lines, entry]) + "\n"))
    return d


# --------------------------------------------------------------------------------- NRGBD
NRGBD_MAX_DEPTH = 10.0  # metres, as the published evaluations clip it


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
                valid = (depth > 0) & (depth <= NRGBD_MAX_DEPTH)
                K = np.array([[focal, 0, w / 2], [0, focal, h / 2], [0, 0, 1]])
                return {
                    "image": img,
                    "depth": np.where(valid, depth, 0),
                    "valid": valid,
                    "K": K,
                    "cam2world": poses[k] @ GL_TO_CV,
                }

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


# --------------------------------------------------------------------------------- DTU
DTU_TEST_SCANS = [1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62, 75, 77, 110, 114, 118]


def read_pfm(path) -> np.ndarray:
    """A single-channel PFM image (top row first)."""
    with open(path, "rb") as f:
        header = f.readline().decode("ascii").strip()
        if header != "Pf":
            raise ValueError(f"{path}: expected a single-channel PFM ('Pf'), found {header!r}")
        w, h = (int(v) for v in f.readline().decode("ascii").split())
        scale = float(f.readline().decode("ascii"))
        data = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4", count=w * h)
    return np.flipud(data.reshape(h, w)).astype(np.float64)


def write_pfm(path, arr: np.ndarray) -> None:
    arr = np.asarray(arr, dtype="<f4")

    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(f"Pf\n{arr.shape[1]} {arr.shape[0]}\n-1\n".encode("ascii"))
            f.write(np.flipud(arr).tobytes())

    atomic_write(path, write)


def read_mvsnet_cam(path) -> tuple[np.ndarray, np.ndarray]:
    """``(cam2world, K)`` from an MVSNet ``*_cam.txt`` (which stores world-to-camera)."""
    lines = Path(path).read_text().split("\n")
    i = lines.index("extrinsic")
    w2c = np.array([[float(v) for v in lines[i + 1 + r].split()] for r in range(4)])
    j = lines.index("intrinsic")
    K = np.array([[float(v) for v in lines[j + 1 + r].split()] for r in range(3)])
    return np.linalg.inv(w2c), K


DTU_MASK_EROSION = 10  # the reference protocol erodes the object masks by a 10 x 10 square


def erode_mask(mask: np.ndarray, size: int = DTU_MASK_EROSION) -> np.ndarray:
    """Binary erosion by a ``size x size`` square, anchored as OpenCV anchors it (offsets
    ``-size//2 .. size - size//2 - 1``); outside the image counts as inside the mask, like
    ``cv2.erode``'s default border. ``(H, W)`` bool -> ``(H, W)`` bool."""
    from scipy.ndimage import minimum_filter

    return minimum_filter(np.asarray(mask, dtype=np.uint8), size=size, mode="constant", cval=1).astype(bool)


def _dtu_depth(scan: Path, k: int) -> np.ndarray:
    npy = scan / "depths" / f"{k:08d}.npy"
    if npy.is_file():
        return np.load(npy, allow_pickle=False).astype(np.float64)
    pfm = scan / "depths" / f"{k:08d}.pfm"
    if pfm.is_file():
        return read_pfm(pfm)
    raise FileNotFoundError(f"{scan / 'depths'}: no depth for view {k} (expected {k:08d}.npy or {k:08d}.pfm)")


def _dtu_mask(scan: Path, k: int) -> np.ndarray | None:
    for sub in ("binary_masks", "masks"):
        path = scan / sub / f"{k:08d}.png"
        if path.is_file():
            m = np.asarray(PIL.Image.open(path).convert("L"), dtype=np.float64) / 255.0
            return erode_mask(m > 0.5)
    return None


def load_dtu(root) -> list[Sequence]:
    root = Path(root)
    scans = sorted((p for p in root.glob("scan*") if p.is_dir()), key=lambda p: int(p.name[4:]))
    test = [p for p in scans if int(p.name[4:]) in DTU_TEST_SCANS]
    seqs = []
    for scan in test or scans:
        images = sorted(p for p in (scan / "images").iterdir() if p.suffix.lower() in (".png", ".jpg"))
        frames = []
        for img in images:
            k = int(img.stem)

            def load(img=img, k=k, scan=scan):
                c2w, K = read_mvsnet_cam(scan / "cams" / f"{k:08d}_cam.txt")
                depth = _dtu_depth(scan, k)
                valid = np.isfinite(depth) & (depth > 0)
                mask = _dtu_mask(scan, k)
                if mask is not None:
                    if mask.shape != depth.shape:
                        raise ValueError(f"{scan}: view {k}: mask {mask.shape} and depth {depth.shape} differ in size")
                    valid &= mask
                return {
                    "image": np.asarray(PIL.Image.open(img).convert("RGB")),
                    "depth": np.where(valid, depth, 0),
                    "valid": valid,
                    "K": K,
                    "cam2world": c2w,
                }

            frames.append(Frame(img.stem, load))
        seqs.append(Sequence(scan.name, frames, units="mm"))
    if not seqs:
        raise FileNotFoundError(f"{root}: no DTU scans (expected scan<N>/images, cams, depths)")
    return seqs


def write_dtu(views, root, scan: int, unit_scale: float = 1000.0, masks=None, depth_format: str = "npy") -> Path:
    """Synthetic views (metres) in the DTU layout, scaled to millimetres. ``masks``: per-view
    object masks for ``binary_masks/`` (default: the valid pixels); ``depth_format``: ``npy``
    (the reference format) or ``pfm`` (MVSNet's)."""
    d = Path(root) / f"scan{scan}"
    for sub in ("images", "cams", "depths", "binary_masks"):
        (d / sub).mkdir(parents=True, exist_ok=True)
    for k, v in enumerate(views):
        w2c = np.linalg.inv(v.cam2world)
        w2c[:3, 3] *= unit_scale
        txt = "extrinsic\n" + "\n".join(" ".join(f"{x:.12g}" for x in r) for r in w2c) + "\n\nintrinsic\n"
        txt += "\n".join(" ".join(f"{x:.12g}" for x in r) for r in v.K) + "\n\n425 2.5\n"
        atomic_write(d / "cams" / f"{k:08d}_cam.txt", lambda t, txt=txt: Path(t).write_text(txt))
        atomic_write(d / "images" / f"{k:08d}.png", lambda t, v=v: PIL.Image.fromarray(v.image).save(t, format="PNG"))
        depth = np.where(v.valid, v.depth * unit_scale, 0).astype(np.float32)
        if depth_format == "npy":

            def write_npy(t, a=depth):
                with open(t, "wb") as f:
                    np.save(f, a)

            atomic_write(d / "depths" / f"{k:08d}.npy", write_npy)
        elif depth_format == "pfm":
            write_pfm(d / "depths" / f"{k:08d}.pfm", depth)
        else:
            raise ValueError(f"depth_format {depth_format!r}: expected npy or pfm")
        m = v.valid if masks is None else masks[k]
        mask = (np.asarray(m) * 255).astype(np.uint8)
        path = d / "binary_masks" / f"{k:08d}.png"
        atomic_write(path, lambda t, m=mask: PIL.Image.fromarray(m).save(t, format="PNG"))
    return d


# --------------------------------------------------------------------------------- COLMAP-based
def _write_colmap_text(folder: Path, views, names: list[str]) -> None:
    from ..io.colmap import w2c_quaternion

    folder.mkdir(parents=True, exist_ok=True)
    h, w = views[0].depth.shape
    cams = [
        f"{k + 1} PINHOLE {w} {h} {v.K[0, 0]:.12g} {v.K[1, 1]:.12g} {v.K[0, 2]:.12g} {v.K[1, 2]:.12g}"
        for k, v in enumerate(views)
    ]
    imgs = []
    for k, (v, n) in enumerate(zip(views, names)):
        q, t = w2c_quaternion(v.cam2world)
        imgs += [f"{k + 1} " + " ".join(f"{x:.15g}" for x in (*q, *t)) + f" {k + 1} {n}", ""]
    atomic_write(folder / "cameras.txt", lambda t: Path(t).write_text("\n".join(cams) + "\n"))
    atomic_write(folder / "images.txt", lambda t: Path(t).write_text("\n".join(imgs) + "\n"))


def _colmap_frames(image_dir: Path, model_dir: Path, depth_fn=None) -> list[Frame]:
    from ..io.colmap import read_model

    cams, images = read_model(model_dir)
    frames = []
    for im in sorted(images, key=lambda r: r["name"]):

        def load(im=im):
            img = np.asarray(PIL.Image.open(image_dir / im["name"]).convert("RGB"))
            h, w = img.shape[:2]
            depth = depth_fn(im["name"], h, w) if depth_fn else np.zeros((h, w))
            depth = np.where(np.isfinite(depth), depth, 0)
            return {
                "image": img,
                "depth": depth,
                "valid": depth > 0,
                "K": cams[im["camera_id"]]["K"].copy(),
                "cam2world": im["cam2world"],
            }

        frames.append(Frame(im["name"], load))
    return frames


def load_eth3d(root) -> list[Sequence]:
    root = Path(root)
    seqs = []
    for scene in sorted(p for p in root.iterdir() if (p / "dslr_calibration_undistorted").is_dir()):

        def depth_fn(name, h, w, scene=scene):
            path = scene / "ground_truth_depth" / "dslr_images" / Path(name).name
            return np.fromfile(path, dtype="<f4").reshape(h, w).astype(np.float64)

        seqs.append(
            Sequence(scene.name, _colmap_frames(scene / "images", scene / "dslr_calibration_undistorted", depth_fn))
        )
    if not seqs:
        raise FileNotFoundError(f"{root}: no ETH3D scenes (expected <scene>/dslr_calibration_undistorted/)")
    return seqs


def write_eth3d(views, root, scene: str) -> Path:
    d = Path(root) / scene
    names = [f"dslr_images_undistorted/DSC_{k:04d}.JPG" for k in range(len(views))]
    (d / "images" / "dslr_images_undistorted").mkdir(parents=True, exist_ok=True)
    (d / "ground_truth_depth" / "dslr_images").mkdir(parents=True, exist_ok=True)
    for v, n in zip(views, names):
        # PNG bytes under the .JPG name keep the test lossless; PIL reads by content.
        atomic_write(d / "images" / n, lambda t, v=v: PIL.Image.fromarray(v.image).save(t, format="PNG"))
        depth = np.where(v.valid, v.depth, np.inf).astype("<f4")
        atomic_write(d / "ground_truth_depth" / "dslr_images" / Path(n).name, lambda t, a=depth: a.tofile(t))
    _write_colmap_text(d / "dslr_calibration_undistorted", views, names)
    return d


def load_tnt(root) -> list[Sequence]:
    from ..io.colmap import has_model

    root = Path(root)
    seqs = []
    for scene in sorted(p for p in root.iterdir() if p.is_dir()):
        model = next((m for m in (scene / "sparse" / "0", scene / "sparse") if has_model(m)), None)
        if model is not None:
            seqs.append(Sequence(scene.name, _colmap_frames(scene / "images", model)))
    if not seqs:
        raise FileNotFoundError(
            f"{root}: no Tanks & Temples scenes (expected <scene>/sparse[/0]/cameras.bin + images.bin or .txt)"
        )
    return seqs


def write_tnt(views, root, scene: str, binary: bool = False, model: str = "PINHOLE", distortion=()) -> Path:
    """Synthetic views in the Tanks & Temples layout: text model in ``sparse/``, or (``binary``)
    a binary model in ``sparse/0`` whose cameras use COLMAP ``model`` with extra ``distortion``
    parameters (for testing how distorted cameras are handled)."""
    from ..io.colmap import CAMERA_MODELS, w2c_quaternion, write_cameras_bin, write_images_bin

    d = Path(root) / scene
    names = [f"{k:06d}.png" for k in range(len(views))]
    (d / "images").mkdir(parents=True, exist_ok=True)
    for v, n in zip(views, names):
        atomic_write(d / "images" / n, lambda t, v=v: PIL.Image.fromarray(v.image).save(t, format="PNG"))
    if not binary:
        _write_colmap_text(d / "sparse", views, names)
        return d
    folder = d / "sparse" / "0"
    folder.mkdir(parents=True, exist_ok=True)
    h, w = views[0].depth.shape
    cams, images = [], []
    for k, (v, n) in enumerate(zip(views, names)):
        fx, fy, cx, cy = v.K[0, 0], v.K[1, 1], v.K[0, 2], v.K[1, 2]
        base = [fx, cx, cy] if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else [fx, fy, cx, cy]
        params = base + list(distortion)
        params += [0.0] * (CAMERA_MODELS[model][1] - len(params))
        cams.append((k + 1, model, w, h, params))
        q, t = w2c_quaternion(v.cam2world)
        images.append((k + 1, q, t, k + 1, n, np.zeros((0, 2)), np.zeros(0, dtype=np.int64)))
    write_cameras_bin(folder / "cameras.bin", cams)
    write_images_bin(folder / "images.bin", images)
    return d


# --------------------------------------------------------------------------------- synthetic
SYNTHETIC_SEQUENCES = [
    ("indoor-textureless", "indoor", {"none": 0.8, "weak": 0.2}),
    ("indoor-repetitive", "indoor", {"repetitive": 0.8, "rich": 0.2}),
    ("object-thin", "object", {"rich": 0.5, "none": 0.5}),
    ("outdoor", "outdoor", {"rich": 0.4, "weak": 0.3, "repetitive": 0.3}),
]


def _synthetic_sequence(
    name: str, kind: str, n_frames: int, size, seed: int, difficulty, min_depth: float = 0.0
) -> Sequence:
    """A rendered sequence; frames are rendered once, when the sequence is first read. Pixels
    whose true depth is below ``min_depth`` (metres) are not valid ground truth."""
    from ..data.synthetic import render_scene

    cache: list = []

    def frame(i: int) -> dict:
        if not cache:
            cache.extend(render_scene(kind, n_views=n_frames, size=size, seed=seed, difficulty=difficulty))
        v = cache[i]
        return {
            "image": v.image,
            "depth": v.depth.astype(np.float64),
            "valid": v.valid & (v.depth >= min_depth),
            "K": v.K,
            "cam2world": v.cam2world,
            "labels": v.labels,
        }

    return Sequence(name, [Frame(f"{i:03d}", lambda i=i: frame(i)) for i in range(n_frames)])


def load_synthetic(
    root=None, n_sequences: int | None = None, n_frames: int = 10, size=(224, 224), seed: int = 0
) -> list[Sequence]:
    """Synthetic sequences (``root`` unused): textureless, repetitive, thin-structure, outdoor."""
    from ..data.synthetic import Difficulty

    out = []
    for k, (name, kind, mix) in enumerate(SYNTHETIC_SEQUENCES[: n_sequences or len(SYNTHETIC_SEQUENCES)]):
        diff = Difficulty(texture_mix=mix, thin_structures=3 if "thin" in name else 1)
        out.append(_synthetic_sequence(name, kind, n_frames, size, seed + k, diff))
    return out


# The held-out benchmark: fixed, so figures compare across commits. 36 sequences of 10 views,
# seeds HELDOUT_FIRST_SEED + k from the evaluation split; kinds cycle indoor / object / outdoor;
# every third scene is dominated by textureless (k % 6 == 0) or repetitive (k % 6 == 3)
# surfaces; the others draw their texture mix, lighting and thin structures from their seed.
# Ground truth nearer than HELDOUT_MIN_DEPTH is not scored: no depth sensor reads a surface 2 cm
# from the lens, and the relative error there (one camera of sequence 06 grazes a wall; 4.3 % of
# that sequence's pixels, none of any other) would outweigh the rest of the benchmark.
HELDOUT_SEQUENCES = 36
HELDOUT_MIN_DEPTH = 0.1  # metres
HELDOUT_FIRST_SEED = 901_000
HELDOUT_DOMINATED = {
    0: ("textureless", {"none": 0.75, "weak": 0.25}),
    3: ("repetitive", {"repetitive": 0.75, "rich": 0.25}),
}


def load_synthetic_heldout(
    root=None, n_frames: int = 10, size=(224, 224), n_sequences: int | None = None
) -> list[Sequence]:
    """``--benchmark synthetic-heldout`` (``root`` unused): see :data:`HELDOUT_SEQUENCES`."""
    out = []
    for k in range(n_sequences or HELDOUT_SEQUENCES):
        name, kind, seed, diff = heldout_sequence(k)
        out.append(_synthetic_sequence(name, kind, n_frames, size, seed, diff, min_depth=HELDOUT_MIN_DEPTH))
    return out


def heldout_sequence(k: int):
    """Sequence ``k`` of the held-out benchmark: ``(name, kind, seed, difficulty)``, what
    :func:`~mono3r.data.synthetic.render_scene` renders it from."""
    from ..data.synthetic import Difficulty, random_difficulty

    if not 0 <= k < HELDOUT_SEQUENCES:
        raise ValueError(f"held-out sequence {k}: expected 0 <= k < {HELDOUT_SEQUENCES}")
    seed = HELDOUT_FIRST_SEED + k
    kind = ("indoor", "object", "outdoor")[k % 3]
    dominated = HELDOUT_DOMINATED.get(k % 6)
    if dominated is not None:
        label, mix = dominated
        diff = Difficulty(texture_mix=mix, thin_structures=1)
    else:
        label, diff = "mixed", random_difficulty(seed)
    return f"{k:02d}-{kind}-{label}", kind, seed, diff


LOADERS = {
    "synthetic": load_synthetic,
    "synthetic-heldout": load_synthetic_heldout,
    "7scenes": load_7scenes,
    "nrgbd": load_nrgbd,
    "dtu": load_dtu,
    "eth3d": load_eth3d,
    "tnt": load_tnt,
}
