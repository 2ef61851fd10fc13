"""Does a sparser pair graph rescue the cameras? One set of pair predictions per sequence, global
alignment on several sub-graphs of it.

    python bench/pair_graphs.py [--model mono3r-mini] [--sequences 6] [--shard 0/2] [--json out.jsonl]

Per held-out sequence (``synthetic-heldout``, 10 views in trajectory order, the frames
``mono3r eval`` takes): the network runs once on the complete graph, then each graph of
``--graphs`` keeps only its pairs of those predictions and is aligned alone (14 iterations), so
the graphs differ in which pairs they trust and in nothing else. Prints mAA@30 / RRA@15 /
RTA@15 per sequence and graph, and the means per kind of scene (indoor, object, outdoor).
If the windows beat ``complete`` indoors, wide pairs are what spoils the cameras; if not, the
adjacent pairs themselves are wrong.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from mono3r.eval.benchmarks import load_synthetic_heldout, sample_frames
from mono3r.eval.metrics import pose_metrics
from mono3r.eval.runner import parse_shard, prepare_frame
from mono3r.models.cpu_inference import optimize_for_cpu_inference_
from mono3r.multiview import global_align, make_pairs, run_pairs
from mono3r.multiview.align import PairPredictions
from mono3r.multiview.reconstruct import load_model

GRAPHS = "complete,swin-1,swin-2,swin-3,swin-2-noncyclic,swin-3-noncyclic,logwin-3-noncyclic"
METRICS = ("mAA@30", "RRA@15", "RTA@15")


def sub_graph(pred: PairPredictions, pairs: list[tuple[int, int]]) -> PairPredictions:
    """The predictions of ``pairs`` (each must be among ``pred.edges``)."""
    index = {tuple(e): i for i, e in enumerate(pred.edges.tolist())}
    return pred.select([index[p] for p in pairs])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="mono3r-mini")
    ap.add_argument("--sequences", type=int, default=6, help="the first N held-out sequences (default 6)")
    ap.add_argument("--graphs", default=GRAPHS, help=f"comma-separated (default {GRAPHS})")
    ap.add_argument("--shard", type=parse_shard, default=None, help="I/N: every N-th sequence from the I-th")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", default=None, help="append one JSON line per sequence")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    graphs = a.graphs.split(",")
    model = load_model(a.model).eval()
    optimize_for_cpu_inference_(model)
    sequences = load_synthetic_heldout(n_frames=10, n_sequences=a.sequences)
    if a.shard:
        sequences = sequences[a.shard[0] :: a.shard[1]]
    rows = []
    for seq in sequences:
        ids = sample_frames(len(seq.frames), 10, 0, seq.name)
        prepared = [prepare_frame(seq.frames[i].load(), 224) for i in ids]
        images = torch.cat([p[0] for p in prepared])
        truth = np.stack([p[1]["cam2world"] for p in prepared])
        t0 = time.perf_counter()
        with torch.no_grad():
            pred = run_pairs(model, images, make_pairs(len(images), "complete"), progress=False)
        row = {"sequence": seq.name, "model": a.model, "pairs_s": round(time.perf_counter() - t0, 1)}
        for g in graphs:
            res = global_align(sub_graph(pred, make_pairs(len(images), g)), n_views=len(images), iters=14)
            m = pose_metrics(res.cam2world.double().numpy(), truth)
            row[g] = {k: round(float(m[k]), 4) for k in METRICS}
        rows.append(row)
        print(seq.name, "  ".join(f"{g} {row[g]['mAA@30']:.3f}" for g in graphs), flush=True)
        if a.json:
            with open(a.json, "a") as f:
                f.write(json.dumps(row) + "\n")
    print(f"\nmeans ({' / '.join(METRICS)})")
    for kind in ("indoor", "object", "outdoor"):
        mine = [r for r in rows if f"-{kind}-" in r["sequence"]]
        if mine:
            cells = [" / ".join(f"{np.mean([r[g][k] for r in mine]):.3f}" for k in METRICS) for g in graphs]
            print(f"  {kind} ({len(mine)}): " + "  ".join(f"{g} {c}" for g, c in zip(graphs, cells)))


if __name__ == "__main__":
    main()
