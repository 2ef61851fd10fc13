"""Does a cross-view completion network use the second view? Its completion loss on held-out
pairs with the true second view against a second view of another scene.

    python bench/croco_heldout.py CROCO [CROCO ...] [--scenes 9] [--mask-ratio 0.9]

Every ordered pair ``(i, j)`` of ``--scenes`` held-out 4-view scenes (evaluation seeds, indoor /
object / outdoor in turn): view i with ``--mask-ratio`` of its patches hidden (the same masks for
every checkpoint and both conditions), completed once from view j and once from view j of the
next scene. A network that reads the second view completes better from the true one; the gap,
per bin of the true relative rotation, says for which pairs. One JSON line per checkpoint.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from mono3r.checkpoints.croco import load_croco
from mono3r.eval.heldout import ANGLE_BINS, heldout_scenes, network_images
from mono3r.eval.metrics import rotation_angle_deg
from mono3r.models.croco import patchify, random_masks
from mono3r.multiview import make_pairs
from mono3r.train.losses import completion_loss


@torch.no_grad()
def completion_gaps(net, scenes, ratio: float) -> list[tuple[float, float, float]]:
    """Per ordered pair: ``(true angle deg, loss from the true view j, loss from another scene's)``."""
    imgs = [network_images(views) for views in scenes]
    g = torch.Generator().manual_seed(0)
    out = []
    for s, views in enumerate(scenes):
        pairs = torch.as_tensor(make_pairs(len(views), "complete"))
        i, j = pairs[:, 0], pairs[:, 1]
        img1, img2 = imgs[s][i], imgs[s][j]
        other = imgs[(s + 1) % len(scenes)][j]
        target = patchify(img1, net.cfg.patch_size)
        masks = random_masks(len(i), target.shape[1], ratio, g)
        for p in range(len(i)):
            sel = slice(p, p + 1)
            true = completion_loss(net(img1[sel], img2[sel], masks[sel]), target[sel], masks[sel])
            wrong = completion_loss(net(img1[sel], other[sel], masks[sel]), target[sel], masks[sel])
            angle = rotation_angle_deg(views[i[p]].cam2world[:3, :3].T @ views[j[p]].cam2world[:3, :3])
            out.append((angle, float(true), float(wrong)))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoints", nargs="+", help="croco checkpoints (--stage croco: RUN/model.safetensors)")
    p.add_argument("--scenes", type=int, default=9)
    p.add_argument("--mask-ratio", type=float, default=0.9)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    scenes = heldout_scenes(a.scenes, 4)
    for ck in a.checkpoints:
        rows = np.array(completion_gaps(load_croco(ck), scenes, a.mask_ratio))
        out = {
            "checkpoint": ck,
            "pairs": len(rows),
            "loss, true view 2": round(float(rows[:, 1].mean()), 4),
            "loss, another scene's view 2": round(float(rows[:, 2].mean()), 4),
        }
        for lo, hi in ANGLE_BINS:
            sel = (rows[:, 0] >= lo) & (rows[:, 0] < hi)
            if sel.any():
                t, w = rows[sel, 1].mean(), rows[sel, 2].mean()
                out[f"true {lo}-{hi} deg"] = {
                    "pairs": int(sel.sum()),
                    "true": round(float(t), 4),
                    "other": round(float(w), 4),
                    "gain": f"{100 * (w - t) / w:.1f} %",
                }
        print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
