"""Has a pairwise network learned relative pose? Predicted against true relative rotation of
held-out pairs, binned by the true angle.

    python bench/pair_rotation.py CKPT [CKPT ...] [--scenes 9]

Every ordered pair of ``--scenes`` held-out 4-view scenes (evaluation seeds, indoor / object /
outdoor in turn). Per bin of the true angle: pairs, the median of predicted / true angle (1: the
network turns view 2 by the whole rotation; 0: it predicts no rotation) and the median error
(:func:`mono3r.eval.heldout.relative_rotations`). One JSON line per checkpoint.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from mono3r.eval.heldout import heldout_scenes, network_images, relative_rotations
from mono3r.multiview import make_pairs, run_pairs
from mono3r.multiview.reconstruct import load_model

BINS = [(0, 10), (10, 30), (30, 60), (60, 180)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoints", nargs="+", help="pairwise checkpoints (or Mono3R ones: their refined output)")
    p.add_argument("--scenes", type=int, default=9)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    scenes = heldout_scenes(a.scenes, 4)
    for ck in a.checkpoints:
        model = load_model(ck)
        rot = []
        for views in scenes:
            pred = run_pairs(model, network_images(views), make_pairs(len(views), "complete"), progress=False)
            rot.append(relative_rotations(pred, np.stack([v.cam2world for v in views])))
        rot = np.concatenate(rot)
        out = {
            "checkpoint": ck,
            "pairs": len(rot),
            "err_median_deg": round(float(np.median(rot[:, 2])), 2),
            "within_15deg": round(float(np.mean(rot[:, 2] < 15)), 3),
        }
        for lo, hi in BINS:
            sel = (rot[:, 0] >= lo) & (rot[:, 0] < hi)
            if sel.any():
                ratio = float(np.median(rot[sel, 1] / np.maximum(rot[sel, 0], 1e-9)))
                out[f"true {lo}-{hi} deg"] = {
                    "pairs": int(sel.sum()),
                    "pred/true": round(ratio, 2),
                    "err_median_deg": round(float(np.median(rot[sel, 2])), 1),
                }
        print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
