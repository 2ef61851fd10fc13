"""How far does a Mono3R model's refinement move the pointmaps, and does it move view 2 as a whole?

    python bench/refiner_motion.py CKPT [CKPT ...] [--scenes 6] [--kind outdoor]

On ``--scenes`` held-out 4-view scenes of ``--kind`` (evaluation seeds), pairs (view 0, view k)
for k = 1..3, both in view 0's frame (the model's output convention). Per checkpoint, one JSON
line with the means over pairs of:
- ``move_valid`` / ``move_sky``: the median of ``|P^N - P^0| / |P^0|`` over view k's pixels with
  true geometry / without (sky): how much the refinement changes the points;
- ``conf_valid`` / ``conf_sky``: the median pairwise confidence ``w^0`` there;
- ``net_shift``: ``|mean(P^N - P^0) of view k - mean(P^N - P^0) of view 0|`` over pixels with true
  geometry, divided by view k's median depth. A rigid shift of one view against the other is what
  moves the relative translation that global alignment reads off the pair; outdoor cameras
  translate by a few percent of the scene depth, so a shift of that size turns the direction;
- ``rel_scale``: ``|log|`` of how much the refinement scales view k's distances from view 0's
  camera against how much it scales view 0's (median ratios ``|P^N| / |P^0|``).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from mono3r.eval.heldout import KINDS, heldout_scenes, network_images
from mono3r.models import Mono3R


def _change(p0: torch.Tensor, pn: torch.Tensor, valid: np.ndarray):
    """One view's refinement ``p0 -> pn`` (H, W, 3): per pixel ``|pn - p0| / |p0|``, the mean
    update over ``valid`` pixels, and the median growth ``|pn| / |p0|`` there."""
    rel = ((pn - p0).norm(dim=-1) / p0.norm(dim=-1).clamp_min(1e-9)).numpy()
    shift = (pn - p0).numpy()[valid].mean(0)
    grow = np.median(pn.norm(dim=-1).numpy()[valid] / p0.norm(dim=-1).numpy()[valid])
    return rel, shift, grow


@torch.no_grad()
def motion(model: Mono3R, scenes) -> dict:
    rec = {k: [] for k in ("move_valid", "move_sky", "conf_valid", "conf_sky", "net_shift", "rel_scale")}
    for views in scenes:
        img = network_images(views)
        n = len(views) - 1
        out = model(img[:1].repeat(n, 1, 1, 1), img[1:])
        (a0, b0), (an, bn) = out.iterates[0], out.iterates[-1]
        for k, view in enumerate(views[1:]):
            valid, sky = view.valid, ~view.valid
            rel, shift_k, grow_k = _change(b0[k], bn[k], valid)
            _, shift_0, grow_0 = _change(a0[k], an[k], views[0].valid)
            conf = out.conf2[k].numpy()
            rec["move_valid"].append(np.median(rel[valid]))
            rec["conf_valid"].append(np.median(conf[valid]))
            if sky.any():
                rec["move_sky"].append(np.median(rel[sky]))
                rec["conf_sky"].append(np.median(conf[sky]))
            depth = np.median(b0[k].numpy()[valid][:, 2])
            rec["net_shift"].append(float(np.linalg.norm(shift_k - shift_0) / abs(depth)))
            # how the refinement rescales view k against view 0 (distances from view 0's camera)
            rec["rel_scale"].append(float(abs(np.log(grow_k / grow_0))))
    return {k: round(float(np.mean(v)), 4) if v else None for k, v in rec.items()} | {"pairs": len(rec["net_shift"])}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoints", nargs="+", help="Mono3R checkpoints (e.g. mono3r-mini)")
    p.add_argument("--scenes", type=int, default=6)
    p.add_argument("--kind", choices=KINDS, default="outdoor")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    scenes = heldout_scenes(a.scenes, 4, kinds=(a.kind,))
    for ckpt in a.checkpoints:
        rec = motion(Mono3R.load(ckpt).eval(), scenes)
        print(json.dumps({"checkpoint": ckpt, "kind": a.kind, **rec}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
