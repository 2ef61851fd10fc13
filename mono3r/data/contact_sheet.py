"""A contact sheet of rendered scenes (one row per scene kind / difficulty), for a look."""

from __future__ import annotations

import numpy as np
import PIL.Image

from .synthetic import Difficulty, render_scene

ROWS = [
    ("indoor", Difficulty()),
    ("indoor", Difficulty(texture_mix={"none": 0.7, "weak": 0.3}, lighting="dim")),
    ("object", Difficulty(specular=True)),
    ("object", Difficulty(texture_mix={"repetitive": 1.0}, lighting="strong")),
    ("outdoor", Difficulty()),
]


def contact_sheet(size=(96, 128), views: int = 4, seed: int = 0) -> np.ndarray:
    rows = []
    for k, (kind, diff) in enumerate(ROWS):
        vs = render_scene(kind, n_views=views, size=size, seed=seed + k, difficulty=diff)
        tiles = []
        for v in vs[: views // 2]:
            d = v.depth
            dn = np.where(v.valid, (d - d[v.valid].min()) / max(np.ptp(d[v.valid]), 1e-6), 0) if v.valid.any() else d
            depth_rgb = (np.stack([dn] * 3, -1) * 255).astype(np.uint8)
            lab = (v.labels.astype(np.float64) / 5 * 255).astype(np.uint8)
            tiles += [v.image, depth_rgb, np.stack([lab] * 3, -1)]
        rows.append(np.concatenate(tiles, axis=1))
    return np.concatenate(rows, axis=0)


if __name__ == "__main__":
    import sys

    PIL.Image.fromarray(contact_sheet()).save(sys.argv[1] if len(sys.argv) > 1 else "contact_sheet.png")
