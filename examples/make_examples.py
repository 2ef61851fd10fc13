"""Render the committed example scenes (seeds from the ``examples`` split, never trained on).

    python examples/make_examples.py        # rewrites examples/<scene>/ (images + gt.json)

``gt.json``: ``{"seed", "kind", "conventions", "images": [{"name", "cam2world" (4x4), "K" (3x3)}]}``,
OpenCV cameras, camera-to-world, pixels with centres at +0.5, metres.
"""

from __future__ import annotations

import json
from pathlib import Path

import PIL.Image

from mono3r.data.splits import EXAMPLES
from mono3r.data.synthetic import render_scene

SCENES = {"room": ("indoor", EXAMPLES.start, 6)}


def main() -> None:
    here = Path(__file__).resolve().parent
    for name, (kind, seed, n) in SCENES.items():
        assert seed in EXAMPLES
        folder = here / name
        folder.mkdir(exist_ok=True)
        views = render_scene(kind, n_views=n, size=(224, 224), seed=seed)
        images = []
        for k, v in enumerate(views):
            file = f"{name}_{k:02d}.png"
            PIL.Image.fromarray(v.image).save(folder / file)
            images.append({"name": file, "cam2world": v.cam2world.tolist(), "K": v.K.tolist()})
        gt = {
            "seed": seed,
            "kind": kind,
            "conventions": "OpenCV camera axes, cam2world 4x4, K in pixels (centres at +0.5), metres",
            "images": images,
        }
        (folder / "gt.json").write_text(json.dumps(gt, indent=1))
        print(f"{folder}: {n} views of a {kind} scene, seed {seed}")


if __name__ == "__main__":
    main()
