"""``mono3r eval``: run the multi-view pipeline per sequence and tabulate the paper's metrics.

Per sequence: ``n_frames`` frames sampled with a fixed seed (ids written to
``OUT/frames/<seq>.json``), preprocessed exactly as the model sees them (ground truth cropped
alike), inference + global alignment for each method, then pose metrics (RRA/RTA@5/10/15,
mAA@30; cameras from global alignment, or ``pose="pnp"`` from the pointmaps)
and point-cloud metrics (Acc/Comp mean/median after a Umeyama Sim(3)) per sequence in
``OUT/<method>/<seq>.json``. Finished sequences are not recomputed. ``summary.md`` /
``summary.csv`` hold the table in the paper's layout with a Δ row (Mono3R − baseline). The
baseline ``dust3r`` is the same pairwise weights with refinement off.
"""

from __future__ import annotations

import csv
import io
import json
import time
from pathlib import Path

import numpy as np
import PIL.Image
import torch
from tqdm.auto import tqdm

from ..checkpoints.state_dict import atomic_write
from ..geometry.pointmaps import depth_to_world
from ..io.images import preprocess_geometry, to_tensor
from ..models import Mono3R
from ..multiview import global_align, make_pairs, run_pairs
from .benchmarks import LOADERS, sample_frames
from .metrics import pointcloud_metrics, pose_metrics

COLUMNS = [
    "mAA@30",
    "RRA@5",
    "RRA@10",
    "RRA@15",
    "RTA@5",
    "RTA@10",
    "RTA@15",
    "acc_mean",
    "acc_med",
    "comp_mean",
    "comp_med",
]
HEADERS = [
    "mAA30↑",
    "RRA5↑",
    "RRA10↑",
    "RRA15↑",
    "RTA5↑",
    "RTA10↑",
    "RTA15↑",
    "Acc-Mean↓",
    "Acc-Med↓",
    "Comp-Mean↓",
    "Comp-Med↓",
]


def prepare_frame(frame: dict, size: int):
    """Image tensor ``(1, 3, H, W)`` in [-1, 1] and ground truth cropped the same way."""
    img = PIL.Image.fromarray(frame["image"])
    (nw, nh), interp, box = preprocess_geometry(img.width, img.height, size)
    x = to_tensor(img.resize((nw, nh), interp).crop(box))
    h0, w0 = frame["depth"].shape
    sx, sy = nw / w0, nh / h0
    depth = np.asarray(PIL.Image.fromarray(frame["depth"].astype(np.float32)).resize((nw, nh), PIL.Image.NEAREST))
    valid = np.asarray(PIL.Image.fromarray(frame["valid"].astype(np.uint8)).resize((nw, nh), PIL.Image.NEAREST)) > 0
    l, t, r, b = box
    depth, valid = depth[t:b, l:r].astype(np.float64), valid[t:b, l:r]
    K = frame["K"].astype(np.float64).copy()
    K[0] *= sx
    K[1] *= sy
    K[0, 2] -= l
    K[1, 2] -= t
    world = depth_to_world(depth, K, frame["cam2world"])
    return x, {"depth": depth, "valid": valid & (depth > 0), "world": world, "cam2world": frame["cam2world"], "K": K}


def run_method(
    model, images: torch.Tensor, gt: list[dict], iters: int, graph: str, progress: bool, pose: str = "align"
) -> dict:
    pairs = make_pairs(len(images), graph)
    t0 = time.perf_counter()
    pred = run_pairs(model, images, pairs, progress=progress)
    res = global_align(pred, n_views=len(images), iters=iters, progress=progress)
    elapsed = time.perf_counter() - t0
    gt_c2w = np.stack([g["cam2world"] for g in gt])
    if pose == "pnp":
        from .poses import pnp_poses

        c2w = pnp_poses(res.pts3d.numpy(), res.K.double().numpy(), res.conf.numpy())
    elif pose == "align":
        c2w = res.cam2world.double().numpy()
    else:
        raise ValueError(f"pose={pose!r}: expected 'align' or 'pnp'")
    metrics = pose_metrics(c2w, gt_c2w)
    valid = np.stack([g["valid"] for g in gt])
    if valid.sum() >= 3:
        metrics.update(pointcloud_metrics(res.pts3d.numpy(), np.stack([g["world"] for g in gt]), valid))
    else:  # pose-only benchmarks (no per-frame depth)
        metrics.update({k: float("nan") for k in ("acc_mean", "acc_med", "comp_mean", "comp_med")})
    return {"metrics": metrics, "time_s": elapsed, "alignment_loss": res.history[-1]["loss"]}


def evaluate(
    benchmark: str,
    root,
    model,
    out,
    baseline: str | None = "dust3r",
    n_frames: int = 10,
    seed: int = 0,
    size: int = 224,
    iters: int = 14,
    graph: str = "complete",
    max_sequences: int | None = None,
    progress: bool = True,
    loader_kwargs: dict | None = None,
    pose: str = "align",
) -> dict:
    """Evaluate ``model`` (Mono3R or a pairwise net) on a benchmark; returns the summary."""
    if benchmark not in LOADERS:
        raise ValueError(f"unknown benchmark {benchmark!r}: expected one of {sorted(LOADERS)}")
    out = Path(out)
    t_start = time.perf_counter()
    kwargs = dict(loader_kwargs or {})
    if benchmark == "synthetic":
        kwargs.setdefault("n_frames", n_frames)
        kwargs.setdefault("n_sequences", max_sequences)
    sequences = LOADERS[benchmark](root, **kwargs)[:max_sequences]
    methods = {}
    if isinstance(model, Mono3R):
        methods["mono3r"] = model
        if baseline == "dust3r":
            methods["dust3r"] = model.pairwise
    else:
        methods["dust3r"] = model
    for seq in tqdm(sequences, desc=f"eval {benchmark}", disable=not progress, unit="seq"):
        safe = seq.name.replace("/", "__")
        todo = {m: net for m, net in methods.items() if not (out / m / f"{safe}.json").is_file()}
        if not todo:
            continue
        ids = sample_frames(len(seq.frames), n_frames, seed, seq.name)
        atomic_write(
            out / "frames" / f"{safe}.json",
            lambda t, ids=ids, seq=seq: Path(t).write_text(
                json.dumps(
                    {"sequence": seq.name, "seed": seed, "frame_ids": ids, "frames": [seq.frames[i].name for i in ids]}
                )
            ),
        )
        prepared = [prepare_frame(seq.frames[i].load(), size) for i in ids]
        images = torch.cat([p[0] for p in prepared])
        gt = [p[1] for p in prepared]
        for name, net in todo.items():
            # bars inside each sequence too: per batch of pairs, per alignment iteration
            r = run_method(net, images, gt, iters, graph, progress=progress, pose=pose)
            r.update(sequence=seq.name, method=name, frame_ids=ids, units=seq.units)
            atomic_write(out / name / f"{safe}.json", lambda t, r=r: Path(t).write_text(json.dumps(r, indent=2)))
    summary = summarize(out, list(methods), benchmark)
    summary["total_time_s"] = time.perf_counter() - t_start
    return summary


def summarize(out, methods: list[str], benchmark: str) -> dict:
    """Mean metrics per method from the per-sequence files; writes summary.md and summary.csv."""
    out = Path(out)
    rows = {}
    for m in methods:
        files = sorted((out / m).glob("*.json"))
        if not files:
            continue
        per = [json.loads(f.read_text())["metrics"] for f in files]
        rows[m] = {
            c: float(np.nanmean([p[c] for p in per])) if not all(np.isnan(p[c]) for p in per) else float("nan")
            for c in COLUMNS
        }
        rows[m]["sequences"] = len(per)
    if "mono3r" in rows and "dust3r" in rows:
        rows["Δ"] = {c: rows["mono3r"][c] - rows["dust3r"][c] for c in COLUMNS}
    md = [f"| Dataset | Method | {' | '.join(HEADERS)} |", "|" + "---|" * (len(HEADERS) + 2)]
    names = {"dust3r": "DUSt3R", "mono3r": "Ours (Mono3R)", "Δ": "Δ"}
    for m, r in rows.items():
        fmt = (lambda v: f"{v:+.3f}") if m == "Δ" else (lambda v: f"{v:.3f}")
        md.append(f"| {benchmark} | {names.get(m, m)} | " + " | ".join(fmt(r[c]) for c in COLUMNS) + " |")
    atomic_write(out / "summary.md", lambda t: Path(t).write_text("\n".join(md) + "\n"))
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["dataset", "method", *COLUMNS])
    for m, r in rows.items():
        w.writerow([benchmark, m, *(f"{r[c]:.6f}" for c in COLUMNS)])
    atomic_write(out / "summary.csv", lambda t: Path(t).write_text(buf.getvalue()))
    return {"benchmark": benchmark, "rows": rows}
