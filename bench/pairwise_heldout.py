"""A pairwise network alone on held-out synthetic scenes: per-pair depth AbsRel after per-view
median scaling (Mono3R-mini's pairwise target: <= 0.10) and the pair's relative rotation.

    python bench/pairwise_heldout.py MODEL [MODEL ...] [--scenes 24] [--seen 6] [--threads 2] \
        [--json out.jsonl] [--kinds indoor ...] [--trajectory pan --baseline 0.1] [--sequences 0 3 ...]

``MODEL``: a pairwise run's ``state.safetensors`` (the mini architecture), a DUSt3R checkpoint,
or a shipped name (``dust3r-mini``; ``mono3r-mini`` scores its pairwise branch, before
refinement). Held-out scenes are the first ``--scenes`` 4-view scenes of the eval split
(:func:`mono3r.eval.heldout.heldout_scenes`), every ordered pair (12 a scene); the first 6 are
reported apart, as the other held-out scripts do. ``--seen K`` also scores the first K training
scenes from new viewpoints: the gap is what was learnt only for the scenes seen. Per bin of the
true rotation angle: pairs, median predicted / true angle (1: the network turns view 2 by the
whole rotation, 0: by none of it), median error. One JSON line per model. ``--kinds`` keeps
scenes of those kinds; ``--trajectory`` and ``--baseline`` change their camera paths
(:func:`mono3r.data.synthetic.trajectory`); ``--sequences K ...`` scores every ordered pair of
those 10-view sequences of the multi-view benchmark instead, the pairs global alignment is given.
"""

from __future__ import annotations

import time

import numpy as np
from common import emit, heldout_models_cli, rotation_bins

from mono3r.eval.heldout import score_pairs
from mono3r.models import Mono3R
from mono3r.train.stages import stage_weights


def load(name: str):
    if name == "mono3r-mini":
        return Mono3R.pretrained().pairwise
    return stage_weights(name, "pairwise")


def summary(absrel: np.ndarray, rot: np.ndarray) -> dict:
    out = {
        "absrel": round(float(absrel.mean()), 4),
        "pairs": len(absrel),
        "rot_err_median_deg": round(float(np.median(rot[:, 2])), 2),
        "rot_within_15deg": round(float(np.mean(rot[:, 2] < 15)), 3),
    }
    return out | rotation_bins(rot)


def main() -> None:
    a, held, seen = heldout_models_cli(__doc__, default_scenes=24, sequences=True)
    for name in a.models:
        t0 = time.perf_counter()
        model = load(name).eval()
        absrel, rot = score_pairs(model, held)
        if a.sequences:
            rec = {"model": name, "sequences": a.sequences, "benchmark": summary(absrel, rot)}
        else:
            rec = {"model": name, f"heldout{a.scenes}": summary(absrel, rot)}
            first = min(6, a.scenes)  # score_pairs stacks the scenes in order, 4 x 3 ordered pairs each
            rec[f"heldout{first}_absrel"] = round(float(absrel[: 12 * first].mean()), 4)
        if seen:
            rec[f"seen{a.seen}"] = summary(*score_pairs(model, seen))
        rec["seconds"] = round(time.perf_counter() - t0, 1)
        emit(rec, a.json)


if __name__ == "__main__":
    main()
