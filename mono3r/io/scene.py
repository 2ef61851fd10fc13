"""The reconstruction result: per-view images, world pointmaps, depth, confidence, cameras.

Conventions: ``cam2world (V, 4, 4)`` OpenCV axes (x right, y down, z forward); ``K (V, 3, 3)``
in pixels with pixel centres at ``+0.5``; depth is z along the optical axis, in the scene's
(arbitrary, unless poses were given) units; ``pts3d`` world points; ``mask`` = conf >= threshold.

Arrays are in the network's pixels (the resized, cropped image the model saw);
``photo_from_network (V, 3, 3)`` maps those pixel coordinates to the original photo's, so
:meth:`Scene.photo_K` and :meth:`Scene.photo_crop` describe the cameras in photo pixels.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..checkpoints.state_dict import atomic_write


@dataclass
class Scene:
    names: list[str]
    images: np.ndarray  # (V, H, W, 3) uint8
    pts3d: np.ndarray  # (V, H, W, 3) float32 world
    depth: np.ndarray  # (V, H, W) float32
    conf: np.ndarray  # (V, H, W) float32
    mask: np.ndarray  # (V, H, W) bool
    cam2world: np.ndarray  # (V, 4, 4) float64
    K: np.ndarray  # (V, 3, 3) float64, network pixels
    info: dict = field(default_factory=dict)
    photo_from_network: np.ndarray | None = None  # (V, 3, 3) float64; None: the photos are the network images
    photo_hw: np.ndarray | None = None  # (V, 2) int64 [H, W] of the photos

    def __post_init__(self):
        v, (h, w) = len(self.names), self.depth.shape[1:3]
        if self.photo_from_network is None:
            self.photo_from_network = np.tile(np.eye(3), (v, 1, 1))
        if self.photo_hw is None:
            self.photo_hw = np.tile(np.array([h, w], dtype=np.int64), (v, 1))

    def photo_K(self, k: int) -> np.ndarray:
        """``(3, 3)`` intrinsics of view ``k`` in the pixels of its original photo."""
        return self.photo_from_network[k] @ self.K[k]

    def photo_crop(self, k: int) -> list[float]:
        """``[x0, y0, x1, y1]``: the part of photo ``k`` the model saw, in the photo's pixels."""
        h, w = self.hw
        (x0, y0), (x1, y1) = self.to_photo_pixels(k, np.array([[0.0, 0.0], [w, h]]))
        return [float(x0), float(y0), float(x1), float(y1)]

    def to_photo_pixels(self, k: int, uv: np.ndarray) -> np.ndarray:
        """``uv (N, 2)`` network pixel coordinates of view ``k`` -> its photo's."""
        a = self.photo_from_network[k]
        return np.asarray(uv, dtype=np.float64) @ a[:2, :2].T + a[:2, 2]

    @property
    def num_views(self) -> int:
        return len(self.names)

    @property
    def hw(self) -> tuple[int, int]:
        return self.depth.shape[1], self.depth.shape[2]

    def summary(self) -> dict:
        h, w = self.hw
        return {
            "views": self.num_views,
            "height": h,
            "width": w,
            "names": self.names,
            "mean_confidence": float(self.conf.mean()),
            "valid_fraction": float(self.mask.mean()),
            "conventions": "cam2world OpenCV axes; K in pixels, pixel centres at +0.5; depth = z",
            **self.info,
        }

    def save(self, path) -> Path:
        """One ``.npz`` with every array and the JSON summary inside (written atomically)."""
        path = Path(path)
        keys = ("images", "pts3d", "depth", "conf", "mask", "cam2world", "K", "photo_from_network", "photo_hw")
        arrays = {k: getattr(self, k) for k in keys}
        arrays["names"] = np.array(self.names)
        arrays["summary_json"] = np.array(json.dumps(self.summary()))

        def write(tmp):
            with open(tmp, "wb") as f:
                np.savez_compressed(f, **arrays)

        return atomic_write(path, write)

    @classmethod
    def load(cls, path) -> Scene:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such scene file")
        with np.load(path, allow_pickle=False) as d:
            missing = {"images", "pts3d", "depth", "conf", "mask", "cam2world", "K", "names"} - set(d.files)
            if missing:
                raise ValueError(f"{path}: not a mono3r scene (missing {sorted(missing)})")
            summary = json.loads(str(d["summary_json"])) if "summary_json" in d.files else {}
            base = {"views", "height", "width", "names", "mean_confidence", "valid_fraction", "conventions"}
            return cls(
                names=[str(n) for n in d["names"]],
                images=d["images"],
                pts3d=d["pts3d"],
                depth=d["depth"],
                conf=d["conf"],
                mask=d["mask"],
                cam2world=d["cam2world"],
                K=d["K"],
                info={k: v for k, v in summary.items() if k not in base},
                photo_from_network=d["photo_from_network"] if "photo_from_network" in d.files else None,
                photo_hw=d["photo_hw"] if "photo_hw" in d.files else None,
            )
