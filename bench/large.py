"""Global alignment at scale: exact synthetic pairs plus noise, for many views.

    python bench/large.py --views N [--graph swin-5] [--size 224] [--iters 14] [--noise 0.01]
                          [--pair-dtype fp32|fp16] [--align-stride K]

An indoor video trajectory of N views is rendered (``mono3r.data.synthetic``, an evaluation
seed); the pairs of the graph get DUSt3R-layout pointmaps from the true depth and poses, each
pair in its own random scale, with noise of ``--noise`` times the depth. The alignment runs in a
child process of its own whose peak resident memory (VmHWM) is reset just before it, so the
peak is the alignment's. Prints the pairs, the bytes of the predictions, that peak (the
predictions and the Python process included) and how much the alignment added to the RSS
before it, the time per pair, and the mean relative rotation and focal errors against the
truth; the last line is::

    views=N pairs=E align_s=T peak_rss_gb=R relrot_deg=X
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np
import torch


def _status_gb(key: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1e6
    return float("nan")


def _reset_peak_rss() -> None:
    """Start the kernel's peak-RSS count (VmHWM) afresh, so it measures what follows."""
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


def child(
    views: int, graph: str, size: int, iters: int, noise: float, pair_dtype: str = "fp32", stride: int = 1
) -> dict:
    from mono3r.data.splits import EVAL
    from mono3r.data.synthetic import render_scene
    from mono3r.eval.metrics import relative_pose_errors
    from mono3r.geometry import pairs_from_ground_truth
    from mono3r.multiview import PairPredictions, global_align, make_pairs

    torch.set_num_threads(2)
    scene = render_scene("indoor", views, (size, size), seed=EVAL.start + 11)
    depth = torch.from_numpy(np.stack([v.depth for v in scene])).double()
    K = torch.from_numpy(np.stack([v.K for v in scene]))
    c2w = torch.from_numpy(np.stack([v.cam2world for v in scene]))
    valid = torch.from_numpy(np.stack([v.valid for v in scene]))
    depth = torch.where(valid, depth, depth[valid].median())  # (no sky indoors; holes get a plausible depth)
    edges = make_pairs(views, graph)
    g = torch.Generator().manual_seed(0)
    scales = 0.5 + 1.5 * torch.rand(len(edges), generator=g, dtype=torch.float64)
    p1, p2 = pairs_from_ground_truth(depth, K, c2w, edges, scales, noise=noise, seed=0)
    conf = torch.full(p1.shape[:-1], 5.0)
    store = {"fp32": torch.float32, "fp16": torch.float16}[pair_dtype]  # as run_pairs holds them
    pred = PairPredictions(torch.tensor(edges), p1.to(store), p2.to(store), conf.to(store), conf.to(store))
    del p1, p2, depth
    pred_gb = sum(t.numel() * t.element_size() for t in (pred.pts1, pred.pts2, pred.conf1, pred.conf2)) / 1e9
    import gc

    gc.collect()
    from mono3r.models.memory import return_memory_to_os

    return_memory_to_os()  # what the set-up freed goes back, so the count below is alignment's
    before = _status_gb("VmRSS")
    _reset_peak_rss()
    t0 = time.perf_counter()
    res = global_align(pred, n_views=views, iters=iters, stride=stride)
    dt = time.perf_counter() - t0
    peak = _status_gb("VmHWM")
    rot, _ = relative_pose_errors(res.cam2world.double().numpy(), c2w.numpy())
    f_true = K[:, 0, 0].numpy()
    f_err = np.abs(res.K[:, 0, 0].double().numpy() - f_true) / f_true
    return {
        "views": views,
        "pairs": len(edges),
        "pred_gb": pred_gb,
        "rss_before_gb": before,
        "peak_rss_gb": peak,
        "align_s": dt,
        "relrot_deg": float(np.mean(rot)),
        "focal_err": float(np.mean(f_err)),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--views", type=int, default=30, help="number of views (default 30)")
    p.add_argument("--graph", default="swin-5", help="pair graph (default swin-5)")
    p.add_argument("--size", type=int, default=224, help="image size (default 224)")
    p.add_argument("--iters", type=int, default=14, help="alignment iterations (default 14)")
    p.add_argument("--noise", type=float, default=0.01, help="noise, fraction of the depth (default 0.01)")
    p.add_argument("--pair-dtype", choices=["fp32", "fp16"], default="fp32", help="predictions' precision")
    p.add_argument("--align-stride", type=int, default=1, help="iterations on every K-th pixel (default 1)")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child:
        print(json.dumps(child(a.views, a.graph, a.size, a.iters, a.noise, a.pair_dtype, a.align_stride)))
        return 0
    cmd = [sys.executable, __file__, "--child", "--views", str(a.views), "--graph", a.graph, "--size", str(a.size)]
    cmd += ["--iters", str(a.iters), "--noise", str(a.noise), "--pair-dtype", a.pair_dtype]
    cmd += ["--align-stride", str(a.align_stride)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    added = r["peak_rss_gb"] - r["rss_before_gb"]
    head = f"{r['views']} views, {r['pairs']} pairs ({a.graph}), {a.size}x{a.size}"
    print(
        f"{head}, {a.iters} iterations, {a.noise:g} noise, predictions in {a.pair_dtype}, align stride {a.align_stride}"
    )
    print(f"  predictions        {r['pred_gb']:.2f} GB")
    print(f"  peak RSS           {r['peak_rss_gb']:.2f} GB ({r['peak_rss_gb'] / r['pred_gb']:.1f}x the predictions)")
    print(f"  added by alignment {added:.2f} GB ({added / r['pred_gb']:.1f}x the predictions)")
    print(f"  alignment          {r['align_s']:.1f} s ({1e3 * r['align_s'] / r['pairs']:.0f} ms per pair)")
    print(f"  relative rotation  {r['relrot_deg']:.4f} deg mean; focal {100 * r['focal_err']:.4f} % mean")
    print(
        f"views={r['views']} pairs={r['pairs']} align_s={r['align_s']:.2f} peak_rss_gb={r['peak_rss_gb']:.2f} "
        f"relrot_deg={r['relrot_deg']:.4f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
