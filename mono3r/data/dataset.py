"""On-disk training data and a DUSt3R-style pair loader.

Layout written by :func:`write_dataset` (close to the preprocessed DUSt3R training sets)::

    DIR/index.json                      format, scenes (name, kind, seed, views, size)
    DIR/<scene>/scene.json              difficulty, materials, surface classes
    DIR/<scene>/rgb/000000.png          8-bit RGB
    DIR/<scene>/depth/000000.png        16-bit, depth = value * depth_scale (metres), 0 = invalid
    DIR/<scene>/labels/000000.png       8-bit surface class (mono3r.data.synthetic.SURFACE_CLASSES)
    DIR/<scene>/cam/000000.npz          camera_intrinsics (3,3) px, camera_pose (4,4) cam2world, depth_scale

Conventions: OpenCV cameras, pixel centres at +0.5, metres.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import PIL.Image
import torch
from tqdm.auto import tqdm

from ..checkpoints.state_dict import atomic_write
from ..geometry.pointmaps import depth_to_world
from .synthetic import SyntheticView, render_scene

FORMAT = "mono3r-synthetic-v1"


def _png(arr: np.ndarray, path: Path):
    atomic_write(path, lambda tmp: PIL.Image.fromarray(arr).save(tmp, format="PNG"))


def write_scene(views: list[SyntheticView], folder: Path) -> None:
    for sub in ("rgb", "depth", "labels", "cam"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    for k, v in enumerate(views):
        stem = f"{k:06d}"
        dmax = float(v.depth.max())
        scale = dmax / 65535 if dmax > 0 else 1.0
        _png(v.image, folder / "rgb" / f"{stem}.png")
        _png(np.round(v.depth / scale).astype(np.uint16), folder / "depth" / f"{stem}.png")
        _png(v.labels, folder / "labels" / f"{stem}.png")

        def cam(tmp, v=v, scale=scale):
            with open(tmp, "wb") as f:
                np.savez(f, camera_intrinsics=v.K, camera_pose=v.cam2world, depth_scale=np.float64(scale))

        atomic_write(folder / "cam" / f"{stem}.npz", cam)
    meta = dict(views[0].meta)
    meta["surface_classes"] = {str(k): n for k, n in meta.get("surface_classes", {}).items()}
    atomic_write(folder / "scene.json", lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=2)))


def write_dataset(
    out,
    scenes: int,
    views: int,
    kind: str = "indoor",
    seed: int = 0,
    size=(224, 224),
    progress: bool = True,
    vary_difficulty: bool = False,
    texture_mix: str | None = None,
    trajectory: str | None = None,
    baseline: float | None = None,
) -> Path:
    """Render and write ``scenes`` scenes of ``views`` views each (seeds ``seed .. seed +
    scenes - 1``); returns the index path. ``kind="mixed"`` cycles indoor / object / outdoor;
    ``vary_difficulty`` draws each scene's difficulty from its seed
    (:func:`~mono3r.data.synthetic.random_difficulty`) instead of the default mix;
    ``texture_mix`` (a name of :data:`~mono3r.data.synthetic.TEXTURE_MIXES`, e.g.
    ``"textureless"``) fixes every scene's texture mix, the rest drawn or default as before;
    ``trajectory`` (one of :data:`~mono3r.data.synthetic.TRAJECTORIES`) the camera path of every
    scene (None: each kind's own); ``baseline`` the camera spacing of the ``pairs`` and ``pan``
    paths, in units of the scene's scale (see :func:`~mono3r.data.synthetic.trajectory`)."""
    from .synthetic import TEXTURE_MIXES, TRAJECTORIES, Difficulty, random_difficulty

    if texture_mix is not None and texture_mix not in TEXTURE_MIXES:
        raise ValueError(f"texture_mix={texture_mix!r}: expected one of {sorted(TEXTURE_MIXES)}")
    if trajectory is not None and trajectory not in TRAJECTORIES:
        raise ValueError(f"trajectory={trajectory!r}: expected one of {', '.join(TRAJECTORIES)}")
    if baseline is not None and (trajectory not in ("pairs", "pan") or not baseline >= 0):
        raise ValueError(
            f"baseline={baseline!r}: expected a number >= 0 with trajectory 'pairs' or 'pan' (got {trajectory!r})"
        )

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    kinds = ["indoor", "object", "outdoor"] if kind == "mixed" else [kind]
    index = {"format": FORMAT, "size": list(size), "scenes": []}
    for s in tqdm(range(scenes), desc="synthesise scenes", disable=not progress, unit="scene"):
        k = kinds[s % len(kinds)]
        name = f"scene_{s:06d}"
        diff = random_difficulty(seed + s) if vary_difficulty else None
        if texture_mix is not None:
            diff = diff or Difficulty()
            diff.texture_mix = dict(TEXTURE_MIXES[texture_mix])
        vs = render_scene(
            k, n_views=views, size=size, seed=seed + s, difficulty=diff, trajectory_kind=trajectory, baseline=baseline
        )
        write_scene(vs, out / name)
        entry = {"name": name, "kind": k, "seed": seed + s, "views": views}
        entry |= {"trajectory": trajectory} if trajectory else {}
        index["scenes"].append(entry | ({"baseline": baseline} if baseline is not None else {}))
    return atomic_write(out / "index.json", lambda tmp: Path(tmp).write_text(json.dumps(index, indent=2)))


def load_view(scene_dir: Path, k: int) -> dict:
    """One stored view as arrays: image, depth (metres), valid, labels, K, cam2world."""
    stem = f"{k:06d}"
    cam = np.load(scene_dir / "cam" / f"{stem}.npz")
    depth = np.asarray(PIL.Image.open(scene_dir / "depth" / f"{stem}.png")).astype(np.float64) * float(
        cam["depth_scale"]
    )
    labels_path = scene_dir / "labels" / f"{stem}.png"
    return {
        "image": np.asarray(PIL.Image.open(scene_dir / "rgb" / f"{stem}.png").convert("RGB")),
        "depth": depth.astype(np.float32),
        "valid": depth > 0,
        "labels": np.asarray(PIL.Image.open(labels_path)) if labels_path.exists() else None,
        "K": cam["camera_intrinsics"].astype(np.float64),
        "cam2world": cam["camera_pose"].astype(np.float64),
    }


def overlap(a: dict, b: dict, stride: int = 8) -> float:
    """Fraction of ``a``'s valid pixels (sub-sampled) visible in ``b`` with consistent depth."""
    h, w = a["depth"].shape
    ok = a["valid"][::stride, ::stride]
    if not ok.any():
        return 0.0
    # Unproject only the sampled pixels: the strided grid is a camera with K scaled by 1/stride
    # (its pixel j+0.5 is the original pixel stride*j + 0.5).
    Ks = a["K"].copy()
    Ks[:2, :2] /= stride
    Ks[:2, 2] = (Ks[:2, 2] - 0.5) / stride + 0.5
    world = depth_to_world(a["depth"][::stride, ::stride], Ks, a["cam2world"])[ok]
    w2c = np.linalg.inv(b["cam2world"])
    pb = world @ w2c[:3, :3].T + w2c[:3, 3]
    z = pb[:, 2]
    front = z > 1e-6
    u = pb[:, 0] / np.where(front, z, 1) * b["K"][0, 0] + b["K"][0, 2]
    v = pb[:, 1] / np.where(front, z, 1) * b["K"][1, 1] + b["K"][1, 2]
    inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    ui, vi = np.clip(u.astype(int), 0, w - 1), np.clip(v.astype(int), 0, h - 1)
    consistent = inside & (np.abs(b["depth"][vi, ui] - z) < 0.05 * z)
    return float(consistent.mean())


def crop_rescale(view: dict, out_hw: tuple[int, int], scale: float, rng) -> dict:
    """Rescale so the image covers ``out_hw`` (times ``scale`` >= 1), then random-crop; K follows.

    Pixel centres at +0.5: scaling by ``s`` maps ``fx, cx`` to ``s fx, s cx``; a crop at
    ``(left, top)`` subtracts them from ``cx, cy``. Depth and labels use nearest resampling.
    """
    h, w = view["depth"].shape
    oh, ow = out_hw
    s = max(oh / h, ow / w) * scale
    nh, nw = max(oh, int(np.ceil(h * s))), max(ow, int(np.ceil(w * s)))
    sx, sy = nw / w, nh / h
    img = PIL.Image.fromarray(view["image"])
    if (nh, nw) != (h, w):
        img = img.resize((nw, nh), PIL.Image.LANCZOS if sx < 1 else PIL.Image.BICUBIC)
        depth = np.asarray(PIL.Image.fromarray(view["depth"]).resize((nw, nh), PIL.Image.NEAREST))
        labels = (
            None
            if view["labels"] is None
            else np.asarray(PIL.Image.fromarray(view["labels"]).resize((nw, nh), PIL.Image.NEAREST))
        )
    else:
        depth, labels = view["depth"], view["labels"]
    top, left = int(rng.integers(0, nh - oh + 1)), int(rng.integers(0, nw - ow + 1))
    K = view["K"].copy()
    K[0] *= sx
    K[1] *= sy
    K[0, 2] -= left
    K[1, 2] -= top
    img = np.asarray(img)[top : top + oh, left : left + ow]
    depth = depth[top : top + oh, left : left + ow]
    return {
        **view,
        "image": img,
        "depth": depth,
        "valid": depth > 0,
        "K": K,
        "labels": None if labels is None else labels[top : top + oh, left : left + ow],
    }


def color_jitter(img: np.ndarray, rng, strength: float = 0.3) -> np.ndarray:
    x = img.astype(np.float64) / 255
    x = x * rng.uniform(1 - strength, 1 + strength)  # brightness
    m = x.mean()
    x = (x - m) * rng.uniform(1 - strength, 1 + strength) + m  # contrast
    g = x.mean(-1, keepdims=True)
    x = (x - g) * rng.uniform(1 - strength, 1 + strength) + g  # saturation
    return (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)


class ViewPairDataset(torch.utils.data.Dataset):
    """Training pairs ``(view1, view2)`` as DUSt3R's datasets yield them, from any pair list and
    view loader. Each view: ``img (3, H, W)`` in [-1, 1], ``depthmap``, ``camera_intrinsics``,
    ``camera_pose`` (cam2world), ``pts3d`` (world, (H, W, 3)), ``valid_mask``, ``true_shape``,
    ``labels`` (or None), ``instance``. Crops/rescales keep the intrinsics exact."""

    def __init__(
        self,
        pairs: list,
        load,
        resolution=(224, 224),
        scale_range=(1.0, 1.3),
        jitter: bool = True,
        seed: int = 0,
        name: str = "pairs",
    ):
        self.pairs, self._load, self.name = list(pairs), load, name
        self.resolution, self.scale_range, self.jitter, self.seed = tuple(resolution), scale_range, jitter, seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Crops, scales and colour jitter are drawn from ``(seed, epoch, index)``: new each epoch,
        the same on a resumed run."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.pairs)

    def _view(self, key, rng) -> dict:
        v = crop_rescale(self._load(key), self.resolution, rng.uniform(*self.scale_range), rng)
        img = color_jitter(v["image"], rng) if self.jitter else v["image"]
        h, w = v["depth"].shape
        pts = depth_to_world(v["depth"], v["K"], v["cam2world"])
        return {
            "img": torch.from_numpy(img.copy()).permute(2, 0, 1).float() / 127.5 - 1,
            "depthmap": torch.from_numpy(v["depth"].copy()),
            "camera_intrinsics": torch.from_numpy(v["K"]).float(),
            "camera_pose": torch.from_numpy(v["cam2world"]).float(),
            "pts3d": torch.from_numpy(pts).float(),
            "valid_mask": torch.from_numpy(v["valid"].copy()),
            "true_shape": torch.tensor([h, w]),
            "labels": None if v.get("labels") is None else torch.from_numpy(v["labels"].copy()),
            "instance": f"{self.name}/{key}",
        }

    def __getitem__(self, idx: int):
        a, b = self.pairs[idx]
        rng = np.random.default_rng((self.seed, self.epoch, idx))
        return self._view(a, rng), self._view(b, rng)


class PairDataset(ViewPairDataset):
    """Pairs from a dataset written by :func:`write_dataset` (``mono3r synth``): every ordered
    view pair of a scene whose overlap lies in ``overlap_range``."""

    def __init__(
        self,
        root,
        resolution=(224, 224),
        overlap_range=(0.1, 1.0),
        scale_range=(1.0, 1.3),
        jitter: bool = True,
        seed: int = 0,
    ):
        root = Path(root)
        index_path = root / "index.json"
        if not index_path.is_file():
            raise FileNotFoundError(f"{index_path}: no dataset index (write one with `mono3r synth`)")
        index = json.loads(index_path.read_text())
        if index.get("format") != FORMAT:
            raise ValueError(f"{index_path}: format {index.get('format')!r}, expected {FORMAT!r}")
        pairs = []
        for sc in index["scenes"]:
            views = [load_view(root / sc["name"], k) for k in range(sc["views"])]
            for i in range(len(views)):
                for j in range(len(views)):
                    if i != j and overlap_range[0] <= overlap(views[i], views[j]) <= overlap_range[1]:
                        pairs.append(((sc["name"], i), (sc["name"], j)))
        self.root = root
        super().__init__(
            pairs, lambda key: load_view(root / key[0], key[1]), resolution, scale_range, jitter, seed, name="synthetic"
        )


def dust3r_dataset(name: str, root, resolution=(224, 224), **kwargs) -> ViewPairDataset:
    """A preprocessed DUSt3R training set (``co3d``, ``scannetpp``, ``arkitscenes``, ``blendedmvs``,
    ``megadepth``, ``waymo``, ``staticthings3d``) as training pairs."""
    from .dust3r_layouts import LAYOUTS

    if name not in LAYOUTS:
        raise ValueError(f"unknown dataset {name!r}: expected one of {sorted(LAYOUTS)}")
    layout_kw = {k: kwargs.pop(k) for k in list(kwargs) if k in ("split", "mask_bg", "final")}
    layout = LAYOUTS[name](root, **layout_kw)
    return ViewPairDataset(layout.pairs, layout.load, resolution, name=name, **kwargs)


class DatasetMix(torch.utils.data.Dataset):
    """Several pair datasets sampled with weights, as DUSt3R mixes its training sets.

    Each epoch draws ``round(epoch_size * w_i / sum(w))`` items of dataset ``i`` (without
    replacement while it has enough, cycling through fresh permutations otherwise), shuffled
    together; :meth:`epoch_order` gives that order for an epoch, a pure function of the seed.
    Indices are global: dataset ``i``'s item ``j`` is ``offset_i + j``.
    """

    def __init__(self, datasets: list, weights: list[float] | None = None, epoch_size: int | None = None, seed=0):
        if not datasets:
            raise ValueError("DatasetMix needs at least one dataset")
        weights = [1.0] * len(datasets) if weights is None else [float(w) for w in weights]
        if len(weights) != len(datasets) or any(not np.isfinite(w) or w <= 0 for w in weights):
            raise ValueError(f"dataset weights {weights}: expected one positive finite weight per dataset")
        for d in datasets:
            if len(d) == 0:
                raise ValueError(f"dataset {getattr(d, 'name', d)!r} has no pairs")
        self.datasets, self.weights, self.seed = list(datasets), weights, seed
        self.offsets = np.cumsum([0] + [len(d) for d in datasets])
        self.epoch_size = int(epoch_size or self.offsets[-1])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def set_epoch(self, epoch: int) -> None:
        for d in self.datasets:
            d.set_epoch(epoch)

    def epoch_order(self, epoch: int) -> list[int]:
        total = sum(self.weights)
        order = []
        for i, (d, w) in enumerate(zip(self.datasets, self.weights)):
            n = int(round(self.epoch_size * w / total))
            rng = np.random.default_rng((self.seed, epoch, i))
            reps = -(-n // len(d))
            idx = np.concatenate([rng.permutation(len(d)) for _ in range(max(reps, 1))])[:n]
            order.append(idx + self.offsets[i])
        order = np.concatenate(order)
        return np.random.default_rng((self.seed, epoch, len(self.datasets))).permutation(order).tolist()

    def __getitem__(self, idx: int):
        i = int(np.searchsorted(self.offsets, idx, side="right")) - 1
        return self.datasets[i][idx - int(self.offsets[i])]
