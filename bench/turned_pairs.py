"""Can a pairwise network recover a pure rotation? Each held-out view paired with itself seen by
its camera turned in place (:func:`mono3r.data.turned.turn_views`: a homography, exact ground
truth, no parallax, mid-grey where the view does not reach).

    python bench/turned_pairs.py MODEL [MODEL ...] [--scenes 12] [--threads 2] [--json out.jsonl]

``MODEL``: a pairwise run's ``state.safetensors`` or ``model.safetensors``, a DUSt3R checkpoint
or a shipped name (``mono3r-mini``: its pairwise branch). Every view of the first ``--scenes``
4-view held-out scenes, each turned by its own draw of
:func:`mono3r.data.turned.random_turns` (pan up to 35, tilt 15, roll 5 deg; seed fixed), both
orders of each pair scored as :func:`mono3r.eval.heldout.relative_rotations` does: median
predicted / true angle and median error, over all pairs and per bin of the true angle. A network
trained with ``--turn-pairs`` has seen such pairs of training views; its figure here against its
figure on ``pairwise_heldout.py --trajectory pan`` (rendered turns, no grey border) tells
whether it read the rotation off the border. One JSON line per model.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from common import emit, rotation_bins

from mono3r.data.turned import random_turns, turn_views
from mono3r.eval.heldout import heldout_scenes, relative_rotations, view_batch
from mono3r.models import Mono3R
from mono3r.multiview.inference import run_pairs
from mono3r.train.stages import stage_weights


def load(name: str):
    if name == "mono3r-mini":
        return Mono3R.pretrained().pairwise
    return stage_weights(name, "pairwise")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("models", nargs="+")
    p.add_argument("--scenes", type=int, default=12, help="held-out scenes of 4 views (each view one pair)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", help="append one record per model (JSON lines)")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    views = [v for scene in heldout_scenes(a.scenes, 4) for v in scene]
    batch = view_batch(views)
    turned = turn_views(batch, random_turns(np.random.default_rng(0), len(views)))
    for name in a.models:
        net = load(name).eval()
        rot = []
        for k in range(len(views)):
            pair = torch.stack([batch["img"][k], turned["img"][k]])
            pred = run_pairs(net, pair, [(0, 1), (1, 0)], progress=False)
            c2w = torch.stack([batch["camera_pose"][k], turned["camera_pose"][k]]).double().numpy()
            rot.append(relative_rotations(pred, c2w))
        rot = np.concatenate(rot)
        rec = {
            "model": name,
            "pairs": len(rot),
            "true_median_deg": round(float(np.median(rot[:, 0])), 1),
            "pred/true": round(float(np.median(rot[:, 1] / np.maximum(rot[:, 0], 1e-9))), 2),
            "err_median_deg": round(float(np.median(rot[:, 2])), 2),
        } | rotation_bins(rot)
        emit(rec, a.json)


if __name__ == "__main__":
    main()
