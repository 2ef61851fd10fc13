"""Global alignment at scale: exact synthetic pairs plus noise, for many views.

    python bench/large.py --views N [--graph swin-5|retrieval-K|...] [--size 224] [--iters 14]
                          [--noise 0.01] [--pair-dtype fp32|fp16] [--align-stride auto|K]
                          [--kind indoor|outdoor|object] [--model mono3r-mini] [--reconstruct]

A video trajectory of N views is rendered (``mono3r.data.synthetic``, an evaluation seed;
indoor by default); the pairs of the graph get DUSt3R-layout pointmaps from the true depth and
poses, each pair in its own random scale, with noise of ``--noise`` times the depth. The
alignment runs in a child process of its own whose peak resident memory (VmHWM) is reset just
before it, so the peak is the alignment's. Prints the pairs, the bytes of the predictions, that
peak (the predictions and the Python process included) and how much the alignment added to the
RSS before it, the time per pair, and the mean relative rotation and focal errors against the
truth.

``--graph retrieval-K`` shuffles the views (``--shuffle-seed``), builds the graph from
``--model``'s encoder descriptors as ``reconstruct`` does, and reports how many of its pairs
overlap in the ground truth (``--min-overlap`` of a view's pixels seen by the other at a
consistent depth) and how many of the overlapping pairs it finds, against ``swin-K`` on the
shuffled order; then how far its alignment's poses are from ``swin-5``'s on the trajectory's
order. ``--reconstruct`` runs the whole ``reconstruct`` with ``--model`` on the rendered images
instead (model load, inference, alignment; peak RSS from before the load). The last line is::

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


def _render(kind: str, views: int, size: int, shuffle_seed: int | None):
    """The benchmark's scene (an evaluation seed), in a seeded random order when ``shuffle_seed``
    is given (an unordered collection). Returns ``(views, order)``: ``order[k]`` is the position
    of view ``k`` on the trajectory."""
    from mono3r.data.splits import EVAL
    from mono3r.data.synthetic import render_scene

    scene = render_scene(kind, views, (size, size), seed=EVAL.start + 11)
    order = np.arange(views)
    if shuffle_seed is not None:
        order = np.random.default_rng(shuffle_seed).permutation(views)
    return [scene[k] for k in order], order


def _overlap(scene, i: int, j: int) -> float:
    """Ground-truth overlap of views ``i`` and ``j``: the larger of the two directions' fractions
    of pixels seen by the other view with consistent depth (the training pairs' measure)."""
    from mono3r.data.dataset import overlap

    a, b = ({"depth": v.depth, "valid": v.valid, "K": v.K, "cam2world": v.cam2world} for v in (scene[i], scene[j]))
    return max(overlap(a, b), overlap(b, a))


def _descriptors(scene, model_name: str) -> torch.Tensor:
    """Global image descriptors ``(V, C)`` from ``model_name``'s pairwise encoder, as
    ``reconstruct --graph retrieval-K`` makes them (only the pairwise part is loaded)."""
    import PIL.Image

    from mono3r.checkpoints import load_pairwise
    from mono3r.checkpoints.mono3r import load_mono3r_part
    from mono3r.checkpoints.registry import resolve_checkpoint
    from mono3r.checkpoints.state_dict import ours_kind
    from mono3r.io.images import to_tensor
    from mono3r.multiview.pairs import image_descriptors

    path = resolve_checkpoint(model_name)
    mono3r_file = path.suffix == ".safetensors" and ours_kind(path) == "mono3r"
    net = (load_mono3r_part(path, "pairwise") if mono3r_file else load_pairwise(path)).eval()
    images = torch.cat([to_tensor(PIL.Image.fromarray(v.image)) for v in scene])
    with torch.no_grad():
        tokens = torch.cat([net.encode(images[k : k + 8]).tokens for k in range(0, len(images), 8)])
    return image_descriptors(tokens)


def _exact_pairs(scene, edges, noise: float, pair_dtype: str):
    from mono3r.geometry import pairs_from_ground_truth
    from mono3r.multiview import PairPredictions

    depth = torch.from_numpy(np.stack([v.depth for v in scene])).double()
    K = torch.from_numpy(np.stack([v.K for v in scene]))
    c2w = torch.from_numpy(np.stack([v.cam2world for v in scene]))
    valid = torch.from_numpy(np.stack([v.valid for v in scene]))
    depth = torch.where(valid, depth, depth[valid].median())  # (no sky indoors; holes get a plausible depth)
    g = torch.Generator().manual_seed(0)
    scales = 0.5 + 1.5 * torch.rand(len(edges), generator=g, dtype=torch.float64)
    p1, p2 = pairs_from_ground_truth(depth, K, c2w, edges, scales, noise=noise, seed=0)
    conf = torch.full(p1.shape[:-1], 5.0)
    store = {"fp32": torch.float32, "fp16": torch.float16}[pair_dtype]  # as run_pairs holds them
    return PairPredictions(torch.tensor(edges), p1.to(store), p2.to(store), conf.to(store), conf.to(store))


def _errors(c2w_pred: np.ndarray, K_pred: np.ndarray, scene) -> tuple[float, float]:
    """Mean relative rotation error (degrees, over all view pairs) and mean relative focal error."""
    from mono3r.eval.metrics import relative_pose_errors

    rot, _ = relative_pose_errors(c2w_pred, np.stack([v.cam2world for v in scene]))
    f_true = np.array([v.K[0, 0] for v in scene])
    return float(np.mean(rot)), float(np.mean(np.abs(K_pred[:, 0, 0] - f_true) / f_true))


def child(
    views: int,
    graph: str,
    size: int,
    iters: int,
    noise: float,
    pair_dtype: str = "fp32",
    stride: int | str = "auto",
    kind: str = "indoor",
    model: str = "mono3r-mini",
    shuffle_seed: int = 0,
    min_overlap: float = 0.3,
) -> dict:
    """Exact pairs + noise through ``global_align``; a retrieval graph is built on the views in
    a shuffled order from ``model``'s encoder descriptors, scored against the true overlaps and
    its alignment compared with ``swin-5`` on the trajectory's order."""
    from mono3r.multiview import global_align, make_pairs
    from mono3r.multiview.pairs import RETRIEVAL, is_retrieval, retrieval_pairs

    torch.set_num_threads(2)
    retrieval = is_retrieval(graph)
    scene, order = _render(kind, views, size, shuffle_seed if retrieval else None)
    out = {"views": views}
    if retrieval:
        k = int(RETRIEVAL.fullmatch(graph).group(1))
        edges = retrieval_pairs(_descriptors(scene, model), k)
        truth = {(i, j) for i in range(views) for j in range(i + 1, views) if _overlap(scene, i, j) >= min_overlap}
        for name, graph_edges in (("retrieval", edges), ("swin_shuffled", make_pairs(views, f"swin-{k}"))):
            unique = {(min(i, j), max(i, j)) for i, j in graph_edges}
            out[f"{name}_pairs"] = len(unique)
            out[f"{name}_overlapping"] = len(unique & truth) / len(unique)
            out[f"{name}_found"] = len(unique & truth) / max(len(truth), 1)
        out["overlapping_of_all"] = len(truth) / (views * (views - 1) // 2)
        unique = {(min(i, j), max(i, j)) for i, j in edges}
        out["trajectory_gap_median"] = float(np.median([abs(order[i] - order[j]) for i, j in unique]))
    else:
        edges = make_pairs(views, graph)
    pred = _exact_pairs(scene, edges, noise, pair_dtype)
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
    rot, f_err = _errors(res.cam2world.double().numpy(), res.K.double().numpy(), scene)
    from mono3r.multiview.align import auto_stride

    out["stride"] = auto_stride(views, size, size) if stride == "auto" else stride
    out.update(pairs=len(edges), pred_gb=pred_gb, rss_before_gb=before, peak_rss_gb=peak, align_s=dt)
    out.update(relrot_deg=rot, focal_err=f_err)
    if retrieval:
        # The same views in the trajectory's order with swin-5: how far the two solutions' poses are.
        from mono3r.eval.metrics import relative_pose_errors

        del pred
        inverse = np.argsort(order)
        ordered = [scene[k] for k in inverse]
        swin = global_align(
            _exact_pairs(ordered, make_pairs(views, "swin-5"), noise, pair_dtype), iters=iters, stride=stride
        )
        diff, _ = relative_pose_errors(res.cam2world.double().numpy()[inverse], swin.cam2world.double().numpy())
        out["vs_swin_deg_mean"], out["vs_swin_deg_max"] = float(np.mean(diff)), float(np.max(diff))
        out["swin_relrot_deg"] = _errors(swin.cam2world.double().numpy(), swin.K.double().numpy(), ordered)[0]
    return out


def child_reconstruct(
    views: int,
    graph: str,
    size: int,
    iters: int,
    pair_dtype: str,
    stride: int,
    kind: str,
    model: str,
    shuffle_seed: int,
) -> dict:
    """The whole ``reconstruct`` (model load, inference, alignment) on the rendered views written
    as PNG files; peak RSS from before the model is loaded."""
    import tempfile
    from pathlib import Path

    import PIL.Image

    from mono3r.multiview import reconstruct
    from mono3r.multiview.pairs import is_retrieval

    torch.set_num_threads(2)
    scene, _ = _render(kind, views, size, shuffle_seed if is_retrieval(graph) else None)
    with tempfile.TemporaryDirectory() as tmp:
        for k, v in enumerate(scene):
            PIL.Image.fromarray(v.image).save(Path(tmp) / f"{k:04d}.png")
        before = _status_gb("VmRSS")
        _reset_peak_rss()
        t0 = time.perf_counter()
        res = reconstruct(
            tmp,
            checkpoint=model,
            graph=graph,
            size=size,
            iters=iters,
            pair_dtype=pair_dtype,
            align_stride=stride,
            progress=False,
        )
        dt = time.perf_counter() - t0
        peak = _status_gb("VmHWM")
    rot, f_err = _errors(res.cam2world, res.K, scene)
    timings = res.info["timings_s"]
    return {
        "views": views,
        "pairs": int(res.info.get("pairs", -1)),
        "rss_before_gb": before,
        "peak_rss_gb": peak,
        "total_s": dt,
        "align_s": float(timings.get("global alignment", float("nan"))),
        "relrot_deg": rot,
        "focal_err": f_err,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--views", type=int, default=30, help="number of views (default 30)")
    p.add_argument(
        "--graph", default="swin-5", help="pair graph: swin-K, logwin-K, complete, retrieval-K (default swin-5)"
    )
    p.add_argument("--size", type=int, default=224, help="image size (default 224)")
    p.add_argument("--iters", type=int, default=14, help="alignment iterations (default 14)")
    p.add_argument("--noise", type=float, default=0.01, help="noise, fraction of the depth (default 0.01)")
    p.add_argument("--pair-dtype", choices=["fp32", "fp16"], default="fp32", help="predictions' precision")
    p.add_argument(
        "--align-stride", default="auto", help="iterations on every K-th pixel, or auto as in reconstruct (default)"
    )
    p.add_argument("--kind", choices=["indoor", "outdoor", "object"], default="indoor", help="scene (default indoor)")
    p.add_argument(
        "--model",
        default="mono3r-mini",
        help="checkpoint whose encoder makes a retrieval graph's descriptors, and that --reconstruct runs",
    )
    p.add_argument("--shuffle-seed", type=int, default=0, help="a retrieval graph's views are shuffled with it")
    p.add_argument("--min-overlap", type=float, default=0.3, help="overlap that makes a pair true (default 0.3)")
    p.add_argument(
        "--reconstruct",
        action="store_true",
        help="run the whole reconstruct with --model on the rendered images instead of exact pairs",
    )
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.align_stride != "auto":
        a.align_stride = int(a.align_stride)
    if a.child:
        args = (a.views, a.graph, a.size, a.iters)
        if a.reconstruct:
            r = child_reconstruct(*args, a.pair_dtype, a.align_stride, a.kind, a.model, a.shuffle_seed)
        else:
            r = child(*args, a.noise, a.pair_dtype, a.align_stride, a.kind, a.model, a.shuffle_seed, a.min_overlap)
        print(json.dumps(r))
        return 0
    cmd = [sys.executable, __file__, "--child"] + sys.argv[1:]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        sys.stderr.write(out.stderr)
        return out.returncode
    r = json.loads(out.stdout.strip().splitlines()[-1])
    head = f"{r['views']} views ({a.kind}), {r['pairs']} pairs ({a.graph}), {a.size}x{a.size}, {a.iters} iterations"
    if a.reconstruct:
        print(f"{head}, whole reconstruct with {a.model}, predictions in {a.pair_dtype}, align stride {a.align_stride}")
        print(f"  peak RSS           {r['peak_rss_gb']:.2f} GB ({r['peak_rss_gb'] - r['rss_before_gb']:.2f} GB added)")
        print(f"  time               {r['total_s']:.1f} s, of which alignment {r['align_s']:.1f} s")
    else:
        added = r["peak_rss_gb"] - r["rss_before_gb"]
        stride = f"{r['stride']}" + (" (auto)" if a.align_stride == "auto" else "")
        print(f"{head}, {a.noise:g} noise, predictions in {a.pair_dtype}, align stride {stride}")
        print(f"  predictions        {r['pred_gb']:.2f} GB")
        print(
            f"  peak RSS           {r['peak_rss_gb']:.2f} GB ({r['peak_rss_gb'] / r['pred_gb']:.1f}x the predictions)"
        )
        print(f"  added by alignment {added:.2f} GB ({added / r['pred_gb']:.1f}x the predictions)")
        print(f"  alignment          {r['align_s']:.1f} s ({1e3 * r['align_s'] / r['pairs']:.0f} ms per pair)")
    print(f"  relative rotation  {r['relrot_deg']:.4f} deg mean; focal {100 * r['focal_err']:.4f} % mean")
    if "retrieval_overlapping" in r:
        print(
            f"  retrieval ({a.model} descriptors, views shuffled with seed {a.shuffle_seed}); a pair overlaps when "
            f">= {a.min_overlap:g} of a view's pixels are seen by the other; "
            f"{100 * r['overlapping_of_all']:.1f} % of all pairs overlap"
        )
        for name, label in (("retrieval", a.graph), ("swin_shuffled", "swin-K on the shuffled order")):
            print(
                f"    {label:28s} {r[name + '_pairs']:4d} pairs: {100 * r[name + '_overlapping']:5.1f} % overlap, "
                f"{100 * r[name + '_found']:5.1f} % of the overlapping pairs found"
            )
        print(f"    median trajectory gap of the retrieved pairs: {r['trajectory_gap_median']:.0f} frames")
        print(
            f"    poses against swin-5 on the trajectory's order: {r['vs_swin_deg_mean']:.4f} deg mean, "
            f"{r['vs_swin_deg_max']:.4f} max (swin-5 itself: {r['swin_relrot_deg']:.4f} deg from the truth)"
        )
    print(
        f"views={r['views']} pairs={r['pairs']} align_s={r['align_s']:.2f} peak_rss_gb={r['peak_rss_gb']:.2f} "
        f"relrot_deg={r['relrot_deg']:.4f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
