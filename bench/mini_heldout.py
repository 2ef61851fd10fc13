"""Mono3R-mini's targets on held-out synthetic scenes (seeds from the eval split, never trained on).

    python bench/mini_heldout.py [--checkpoint mono3r-mini] [--baseline dust3r-mini] \
        [--scenes 12] [--sequences 5] [--seen 0] [--json out.json]

Prints, per model:
- monocular branch: depth AbsRel after per-image scale+shift, sky IoU (target <= 0.12, >= 0.95);
- pairwise (P^0 for Mono3R, the network for DUSt3R): per-pair AbsRel after per-view median
  scaling (target <= 0.10); for Mono3R also the refined P^N;
- 10-view indoor sequences after global alignment: RRA@15, RTA@15, mAA@30 (targets 0.95 / 0.85 / 0.70);
- the committed examples: max per-camera rotation error (target < 5 deg).
With ``--seen K``, the monocular and pairwise figures also on K training scenes seen from new
viewpoints (:func:`mono3r.eval.heldout.training_scenes`): the gap to the held-out figures is
what the model learnt only for the scenes it saw.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from mono3r.checkpoints import load_pairwise
from mono3r.data.splits import EVAL
from mono3r.eval.heldout import (
    evaluate_monocular,
    evaluate_multiview,
    evaluate_pairs,
    heldout_scenes,
    training_scenes,
)
from mono3r.eval.metrics import camera_errors
from mono3r.models import Mono3R
from mono3r.multiview import reconstruct

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _examples(checkpoint: str) -> dict:
    out = {}
    for gt_file in sorted(EXAMPLES.glob("*/gt.json")):
        gt = json.loads(gt_file.read_text())
        scene = reconstruct(gt_file.parent, checkpoint=checkpoint, progress=False)
        true = {im["name"]: np.asarray(im["cam2world"]) for im in gt["images"]}
        err = camera_errors(scene.cam2world, np.stack([true[n] for n in scene.names]))
        out[gt_file.parent.name] = float(err["rot_deg"].max())
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", default="mono3r-mini")
    p.add_argument("--baseline", default="dust3r-mini", help="pairwise-only checkpoint, or 'none'")
    p.add_argument("--scenes", type=int, default=12, help="held-out scenes of 4 views (mono + pair metrics)")
    p.add_argument("--sequences", type=int, default=5, help="10-view indoor sequences (pose metrics)")
    p.add_argument("--seen", type=int, default=0, help="training scenes of 4 views, scored too (generalisation gap)")
    p.add_argument("--json", help="write the figures here too")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    t0 = time.perf_counter()
    scenes = heldout_scenes(a.scenes, 4)
    # The sequences start after the 4-view scenes' seeds: no scene is counted twice.
    seqs = heldout_scenes(a.sequences, 10, first_seed=EVAL.start + a.scenes, kinds=("indoor",))
    print(
        f"rendered {a.scenes} scenes x 4 views, {a.sequences} indoor sequences x 10 views in "
        f"{time.perf_counter() - t0:.1f} s"
    )
    report = {}
    model = Mono3R.load(a.checkpoint)
    r = {"monocular": evaluate_monocular(model.monocular, scenes)}
    r["pairwise_PN"] = evaluate_pairs(model, scenes)
    r["pairwise_P0"] = evaluate_pairs(model.pairwise, scenes)  # the same weights before refinement
    if a.seen:
        seen = training_scenes(a.seen, 4)
        r["monocular_seen_scenes"] = evaluate_monocular(model.monocular, seen)
        r["pairwise_P0_seen_scenes"] = evaluate_pairs(model.pairwise, seen)
    if seqs:  # --sequences 0: the per-branch figures alone
        r["multiview"] = evaluate_multiview(model, seqs)
    r["examples_max_rot_deg"] = _examples(a.checkpoint)
    report[a.checkpoint] = r
    if a.baseline != "none":
        net = load_pairwise(a.baseline)
        report[a.baseline] = {
            "pairwise": evaluate_pairs(net, scenes),
            **({"multiview": evaluate_multiview(net, seqs)} if seqs else {}),
            "examples_max_rot_deg": _examples(a.baseline),
        }
    for name, r in report.items():
        print(f"== {name}")
        for k, v in r.items():
            print(f"  {k:22s} {json.dumps(v)}")
    print(f"total {time.perf_counter() - t0:.1f} s")
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
