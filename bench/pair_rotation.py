"""Has a pairwise network learned relative pose? Predicted against true relative rotation of
held-out pairs, binned by the true angle.

    python bench/pair_rotation.py CKPT [CKPT ...] [--scenes 9] [--attention] [--seen]

Every ordered pair of ``--scenes`` held-out 4-view scenes (evaluation seeds, indoor / object /
outdoor in turn). Per bin of the true angle: pairs, the median of predicted / true angle (1: the
network turns view 2 by the whole rotation; 0: it predicts no rotation) and the median error
(:func:`mono3r.eval.heldout.relative_rotations`). One JSON line per checkpoint.

With ``--seen``, the first ``--scenes`` training scenes instead, from new viewpoints
(:func:`mono3r.eval.heldout.training_scenes`). With ``--attention``, also where the decoder's
cross-attention looks: per decoder block, the share of tokens (with a ground-truth partner in
the other view, :func:`mono3r.geometry.patch_correspondences`) whose head-averaged attention
peaks on that partner, over all pairs and per bin of the true angle. Chance is ``1 / tokens`` (0.005 at 224).
A cross-view completion checkpoint (``mono3r train --stage croco``) has no pointmap heads: for it
only the attention is scored (always), in the decoder a pairwise run from it starts with.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from mono3r.checkpoints.croco import is_croco, load_croco, pairwise_from_croco
from mono3r.eval.heldout import (
    ANGLE_BINS,
    heldout_scenes,
    rotations_by_angle,
    scene_rotations,
    training_scenes,
    view_batch,
)
from mono3r.eval.metrics import rotation_angle_deg
from mono3r.models import PairwiseNet
from mono3r.models.pairwise import cross_attention_scores
from mono3r.multiview import make_pairs
from mono3r.multiview.reconstruct import load_model
from mono3r.train.losses import attention_match_loss
from mono3r.train.stages import view_correspondences


@torch.no_grad()
def attention_peaks(net: PairwiseNet, views) -> list[tuple[float, list[float]]]:
    """Per ordered pair ``(i, j)`` of one scene: the true relative rotation angle (degrees) and,
    per decoder block, the share of view i's matched tokens whose attention on view j peaks on
    their partner."""
    pairs = torch.as_tensor(make_pairs(len(views), "complete"))
    i, j = pairs[:, 0], pairs[:, 1]
    batch = view_batch(views, torch.float64)
    target, matched = view_correspondences(
        {k: t[i] for k, t in batch.items()}, {k: t[j] for k, t in batch.items()}, net.cfg.patch_size
    )
    with cross_attention_scores(net) as scores:
        net(batch["img"][i], batch["img"][j])
    first = sorted((k, logits) for view, k, logits in scores if view == 0)
    out = []
    for p in range(len(pairs)):
        angle = rotation_angle_deg(views[i[p]].cam2world[:3, :3].T @ views[j[p]].cam2world[:3, :3])
        accs = [float(attention_match_loss(lg[p : p + 1], target[p : p + 1], matched[p : p + 1])[1]) for _, lg in first]
        out.append((angle, accs))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoints", nargs="+", help="pairwise checkpoints (or Mono3R ones: their refined output)")
    p.add_argument("--scenes", type=int, default=9)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--attention", action="store_true", help="also: does cross-attention find the partner token")
    p.add_argument("--seen", action="store_true", help="training scenes (new viewpoints) instead of held-out ones")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    scenes = (training_scenes if a.seen else heldout_scenes)(a.scenes, 4)
    for ck in a.checkpoints:
        if is_croco(ck):
            # cross-view completion pretraining: no pointmap heads, so no rotation; its decoder is
            # what a pairwise run from it starts with (both views whole)
            net = pairwise_from_croco(load_croco(ck)).eval()
            out = {"checkpoint": ck, "croco": True}
            attention_summary(out, [p for views in scenes for p in attention_peaks(net, views)])
            print(json.dumps(out), flush=True)
            continue
        model = load_model(ck)
        rot = scene_rotations(model, scenes)
        net = getattr(model, "pairwise", model)
        out = {
            "checkpoint": ck,
            "pairs": len(rot),
            "err_median_deg": round(float(np.median(rot[:, 2])), 2),
            "within_15deg": round(float(np.mean(rot[:, 2] < 15)), 3),
        }
        for (lo, hi), (pairs, ratio, err) in rotations_by_angle(rot).items():
            out[f"true {lo}-{hi} deg"] = {"pairs": pairs, "pred/true": round(ratio, 2), "err_median_deg": round(err, 1)}
        if a.attention:
            attention_summary(out, [p for views in scenes for p in attention_peaks(net, views)])
        print(json.dumps(out), flush=True)
    return 0


def attention_summary(out: dict, peaks: list[tuple[float, list[float]]]) -> None:
    """Add :func:`attention_peaks`' shares to ``out``: per block over all pairs, and per bin of
    the true angle."""
    angle = np.array([x[0] for x in peaks])
    acc = np.array([x[1] for x in peaks])  # (pairs, blocks)
    out["attention peak on partner, per block"] = [round(float(x), 3) for x in acc.mean(0)]
    for lo, hi in ANGLE_BINS:
        sel = (angle >= lo) & (angle < hi)
        if sel.any():
            out.setdefault(f"true {lo}-{hi} deg", {"pairs": int(sel.sum())})
            out[f"true {lo}-{hi} deg"]["attention per block"] = [round(float(x), 3) for x in acc[sel].mean(0)]


if __name__ == "__main__":
    raise SystemExit(main())
