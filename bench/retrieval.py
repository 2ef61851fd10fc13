"""The retrieval pair graph on a shuffled synthetic collection: how many of its pairs overlap.

    python bench/retrieval.py [--views 30] [--k 5] [--checkpoint mono3r-mini] [--kind outdoor]

A video trajectory (an evaluation seed; outdoor by default, where views far apart do not
overlap) is rendered and its order shuffled. The pairwise encoder of ``--checkpoint`` gives
each image its descriptor; ``retrieval-K`` pairs them. A pair *overlaps* when at least
``--min-overlap`` of view i's pixels land inside view j at a consistent depth (from the true
depth and poses). Prints the fraction of retrieved pairs that overlap, the fraction of all
overlapping pairs retrieved, and the same for ``swin-K`` on the shuffled order (what a
sequential graph does to an unordered collection).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from mono3r.data.splits import EVAL
from mono3r.data.synthetic import render_scene
from mono3r.io.images import to_tensor
from mono3r.multiview.pairs import image_descriptors, make_pairs, retrieval_pairs


def overlap(views, i: int, j: int) -> float:
    """The fraction of view i's valid pixels seen by view j at a consistent depth (5 %)."""
    a, b = views[i], views[j]
    h, w = a.depth.shape
    vv, uu = np.mgrid[0:h, 0:w]
    ok = a.valid & (a.depth > 0)
    rays = np.stack([(uu + 0.5 - a.K[0, 2]) / a.K[0, 0], (vv + 0.5 - a.K[1, 2]) / a.K[1, 1], np.ones((h, w))], -1)
    world = (rays * a.depth[..., None]) @ a.cam2world[:3, :3].T + a.cam2world[:3, 3]
    w2c = np.linalg.inv(b.cam2world)
    cam = world[ok] @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    front = z > 1e-6
    u = np.floor(cam[front, 0] / z[front] * b.K[0, 0] + b.K[0, 2]).astype(int)
    v = np.floor(cam[front, 1] / z[front] * b.K[1, 1] + b.K[1, 2]).astype(int)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    seen = np.zeros(len(z), bool)
    idx = np.nonzero(front)[0][inside]
    seen[idx] = np.abs(b.depth[v[inside], u[inside]] - z[idx]) < 0.05 * z[idx]
    return float(seen.mean()) if len(z) else 0.0


def main() -> int:
    from mono3r.checkpoints import load_pairwise
    from mono3r.checkpoints.mono3r import load_mono3r_part
    from mono3r.checkpoints.registry import resolve_checkpoint
    from mono3r.checkpoints.state_dict import ours_kind

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--views", type=int, default=30, help="collection size (default 30)")
    p.add_argument("--k", type=int, default=5, help="neighbours per image (default 5)")
    p.add_argument("--checkpoint", default="mono3r-mini", help="model whose encoder gives the descriptors")
    p.add_argument("--kind", default="outdoor", choices=["indoor", "object", "outdoor"], help="scene kind")
    p.add_argument("--min-overlap", type=float, default=0.3, help="overlap that makes a pair true (default 0.3)")
    a = p.parse_args()
    torch.set_num_threads(2)
    views = render_scene(a.kind, a.views, (224, 224), seed=EVAL.start + 13)
    order = np.random.default_rng(0).permutation(a.views)
    views = [views[k] for k in order]
    path = resolve_checkpoint(a.checkpoint)
    mono3r_file = path.suffix == ".safetensors" and ours_kind(path) == "mono3r"
    net = (load_mono3r_part(path, "pairwise") if mono3r_file else load_pairwise(path)).eval()
    import PIL.Image

    images = torch.cat([to_tensor(PIL.Image.fromarray(v.image)) for v in views])
    with torch.no_grad():
        enc = net.encode(images)
    truth = {(i, j) for i in range(a.views) for j in range(i) if overlap(views, i, j) >= a.min_overlap}
    print(f"{a.views} shuffled {a.kind} views; {len(truth)} of {a.views * (a.views - 1) // 2} pairs overlap")
    for name, pairs in (
        (f"retrieval-{a.k}", retrieval_pairs(image_descriptors(enc.tokens), a.k)),
        (f"swin-{a.k} (shuffled order)", make_pairs(a.views, f"swin-{a.k}")),
    ):
        undirected = {(max(i, j), min(i, j)) for i, j in pairs}
        hit = len(undirected & truth)
        print(
            f"  {name:28s} {len(undirected):4d} pairs: {100 * hit / len(undirected):5.1f} % overlap, "
            f"{100 * hit / max(len(truth), 1):5.1f} % of the overlapping pairs found"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
