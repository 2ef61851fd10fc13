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
from .metrics import align_sim3, pointcloud_metrics, pose_metrics, region_depth_metrics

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
REGIONS = ["rich", "weak", "textureless", "repetitive", "thin", "all"]
ALL_COLUMNS = COLUMNS + [f"absrel@{k}" for k in REGIONS] + [f"delta@{k}" for k in REGIONS] + ["registered"]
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
    gt = {"depth": depth, "valid": valid & (depth > 0), "world": world, "cam2world": frame["cam2world"], "K": K}
    if frame.get("labels") is not None:
        labels = np.asarray(PIL.Image.fromarray(frame["labels"].astype(np.uint8)).resize((nw, nh), PIL.Image.NEAREST))
        gt["labels"] = labels[t:b, l:r]
    return x, gt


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
    metrics.update(_region_metrics(res.depth.numpy(), gt, valid))
    metrics["registered"] = 1.0  # every view gets a camera
    return {"metrics": metrics, "time_s": elapsed, "alignment_loss": res.history[-1]["loss"]}


def _region_metrics(pred_depth, gt: list[dict], valid) -> dict:
    labels = np.stack([g["labels"] for g in gt]) if all("labels" in g for g in gt) else None
    return region_depth_metrics(pred_depth, np.stack([g["depth"] for g in gt]), valid, labels)


def run_colmap(images: torch.Tensor, gt: list[dict]) -> dict:
    """The classical anchor on the same frames: pycolmap's SIFT, exhaustive matching and
    incremental mapping. Views it does not register count as failures (180° in every pair they
    are in). Acc/Comp: its sparse points after the Sim(3) of its camera centres onto the true
    ones (needs 3 registered views), nearest-neighbour distances both ways; no dense depth."""
    from .colmap_method import colmap_reconstruct

    t0 = time.perf_counter()
    rgb = ((images.permute(0, 2, 3, 1).numpy() + 1) * 127.5).round().clip(0, 255).astype(np.uint8)
    c2w, registered, points = colmap_reconstruct(rgb)
    elapsed = time.perf_counter() - t0
    gt_c2w = np.stack([g["cam2world"] for g in gt])
    metrics = pose_metrics(c2w, gt_c2w, registered=registered)
    metrics.update(sparse_pointcloud_metrics(c2w, registered, points, gt))
    metrics.update({f"{m}@{k}": float("nan") for m in ("absrel", "delta") for k in REGIONS})  # no dense depth
    metrics["registered"] = float(registered.mean())
    return {"metrics": metrics, "time_s": elapsed, "registered": registered.tolist(), "points": len(points)}


def sparse_pointcloud_metrics(c2w, registered, points, gt: list[dict]) -> dict:
    from scipy.spatial import cKDTree

    nan = {k: float("nan") for k in ("acc_mean", "acc_med", "comp_mean", "comp_med")}
    valid = np.stack([g["valid"] for g in gt])
    if registered.sum() < 3 or len(points) == 0 or valid.sum() < 3:
        return nan
    true_c = np.stack([g["cam2world"][:3, 3] for g in gt])[registered]
    s, R, t = align_sim3(c2w[registered, :3, 3], true_c)
    pts = s * points @ R.T + t
    truth = np.stack([g["world"] for g in gt])[valid]
    acc = cKDTree(truth).query(pts)[0]
    comp = cKDTree(pts).query(truth)[0]
    return {
        "acc_mean": float(acc.mean()),
        "acc_med": float(np.median(acc)),
        "comp_mean": float(comp.mean()),
        "comp_med": float(np.median(comp)),
    }


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` -> ``(I, N)``, the share ``evaluate(shard=...)`` computes; ``0 <= I < N``."""
    i, sep, n = text.partition("/")
    try:
        shard = (int(i), int(n))
    except ValueError:
        shard = None
    if not sep or shard is None or not (shard[1] >= 1 and 0 <= shard[0] < shard[1]):
        raise ValueError(f"{text!r}: expected I/N with 0 <= I < N, e.g. 0/2 and 1/2")
    return shard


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
    name: str | None = None,
    baselines: dict | None = None,
    classical: tuple[str, ...] = (),
    shard: tuple[int, int] | None = None,
) -> dict:
    """Evaluate ``model`` (Mono3R or a pairwise net) on a benchmark; returns the summary.

    Methods (each a row, named as given): ``model`` as ``name`` (default ``mono3r`` / ``dust3r``);
    with ``baseline="dust3r"`` a Mono3R model's own pairwise branch, refinement off (``NAME
    (refinement off)``, or ``dust3r`` under the default name); every model of ``baselines``
    (``{name: model}``, e.g. a separately trained DUSt3R-mini); and ``classical`` methods
    (``"colmap"``). The Δ row is ``model`` minus the first of ``baselines``, else minus the
    refinement-off row.

    ``shard=(i, n)`` computes only the sequences whose index is ``i`` modulo ``n``, so ``n``
    processes or machines writing to one ``out`` split a benchmark; each summary covers the
    results present so far, and a last run without ``shard`` (nothing left to compute) gives
    the whole table."""
    if benchmark not in LOADERS:
        raise ValueError(f"unknown benchmark {benchmark!r}: expected one of {sorted(LOADERS)}")
    out = Path(out)
    t_start = time.perf_counter()
    kwargs = dict(loader_kwargs or {})
    if benchmark in ("synthetic", "synthetic-heldout"):
        kwargs.setdefault("n_frames", n_frames)
        kwargs.setdefault("n_sequences", max_sequences)
    sequences = LOADERS[benchmark](root, **kwargs)[:max_sequences]
    if shard is not None:
        index, count = shard
        if not (count >= 1 and 0 <= index < count):
            raise ValueError(f"shard={shard!r}: expected (i, n) with n >= 1 and 0 <= i < n")
    methods = {}
    main = name or ("mono3r" if isinstance(model, Mono3R) else "dust3r")
    methods[main] = model
    off = None
    if isinstance(model, Mono3R) and baseline == "dust3r":
        off = "dust3r" if name is None else f"{main} (refinement off)"
        methods[off] = model.pairwise
    for b_name, b_model in (baselines or {}).items():
        if b_name in methods:
            raise ValueError(f"baseline name {b_name!r} is used twice")
        methods[b_name] = b_model
    for c in classical:
        if c != "colmap":
            raise ValueError(f"--methods {c!r}: the classical method available is 'colmap'")
        methods["colmap"] = "colmap"
    reference = next(iter(baselines)) if baselines else off
    # A result file counts only for the very weights that made it: a method name (e.g. a
    # shipped model retrained under the same name) with other weights is evaluated afresh.
    from ..multiview.cache import module_digest

    def digest(net) -> str:
        if isinstance(net, str):
            return net
        if isinstance(net, Mono3R) and net.refiner.is_identity():
            # an untrained refiner is the identity whatever its (random) other weights
            return module_digest(net.pairwise) + module_digest(net.monocular) + ":identity-refiner"
        return module_digest(net)

    digests = {m: digest(net) for m, net in methods.items()}
    seq_files = [seq.name.replace("/", "__") for seq in sequences]
    mine = sequences if shard is None else sequences[shard[0] :: shard[1]]
    for seq in tqdm(mine, desc=f"eval {benchmark}", disable=not progress, unit="seq"):
        safe = seq.name.replace("/", "__")
        todo = {m: net for m, net in methods.items() if not _result_is_current(out, m, safe, digests[m])}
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
        for m, net in todo.items():
            if isinstance(net, str):  # a classical method
                r = run_colmap(images, gt)
            else:
                # bars inside each sequence too: per batch of pairs, per alignment iteration
                r = run_method(net, images, gt, iters, graph, progress=progress, pose=pose)
            r.update(sequence=seq.name, method=m, frame_ids=ids, units=seq.units, model_digest=digests[m])
            atomic_write(
                out / method_folder(m) / f"{safe}.json", lambda t, r=r: Path(t).write_text(json.dumps(r, indent=2))
            )
    summary = summarize(out, list(methods), benchmark, main, reference, sequences=seq_files)
    summary["total_time_s"] = time.perf_counter() - t_start
    return summary


def method_folder(method: str) -> str:
    """The per-sequence results folder of a method (its name, made a safe folder name)."""
    return "".join(ch if ch.isalnum() or ch in "-_.() " else "_" for ch in method).strip(" .") or "_"


def _result_is_current(out: Path, method: str, safe: str, digest: str) -> bool:
    path = out / method_folder(method) / f"{safe}.json"
    if not path.is_file():
        return False
    try:
        return json.loads(path.read_text()).get("model_digest") == digest
    except json.JSONDecodeError:
        return False  # a damaged file is recomputed


def sequence_results(out, method: str, sequences: list[str] | None = None) -> dict[str, dict]:
    """``{sequence file stem: result record}`` (``metrics``, ``time_s``, ...) of ``method``'s
    results in ``out``, sorted by stem; only those of ``sequences`` if given, e.g. to average over
    a subset of a benchmark."""
    files = sorted((Path(out) / method_folder(method)).glob("*.json"))
    if sequences is not None:
        keep = set(sequences)
        files = [f for f in files if f.stem in keep]
    return {f.stem: json.loads(f.read_text()) for f in files}


def mean_metrics(per: list[dict], columns: list[str]) -> dict[str, float]:
    """Per column, the mean over the finite values of ``per`` (metric dicts); NaN where none is."""
    return {c: _mean(p.get(c, float("nan")) for p in per) for c in columns}


def summarize(
    out,
    methods: list[str],
    benchmark: str,
    main: str | None = None,
    reference: str | None = None,
    sequences: list[str] | None = None,
) -> dict:
    """Mean metrics per method from the per-sequence files; writes summary.md and summary.csv
    (one row per method, ``method`` as named, then the Δ row: ``main`` minus ``reference``).
    ``sequences``: the file stems of this run's sequences (default: every file in the folder),
    so a ``--limit`` run is not averaged with files an earlier, longer run left there."""
    out = Path(out)
    rows = {}
    for m in methods:
        per = [r["metrics"] for r in sequence_results(out, m, sequences).values()]
        if not per:
            continue
        rows[m] = mean_metrics(per, ALL_COLUMNS)
        rows[m]["sequences"] = len(per)
    if main in rows and reference in rows:
        rows["Δ"] = {c: rows[main][c] - rows[reference][c] for c in ALL_COLUMNS}
    md = [f"| Dataset | Method | {' | '.join(HEADERS)} |", "|" + "---|" * (len(HEADERS) + 2)]
    names = {"dust3r": "DUSt3R", "mono3r": "Ours (Mono3R)", "Δ": "Δ"}
    for m, r in rows.items():
        fmt = (lambda v: f"{v:+.3f}") if m == "Δ" else (lambda v: f"{v:.3f}")
        md.append(f"| {benchmark} | {names.get(m, m)} | " + " | ".join(fmt(r[c]) for c in COLUMNS) + " |")
    if any(not np.isnan(r["absrel@all"]) for r in rows.values()):
        md += ["", "Depth AbsRel by surface class (per-view median scaling; lower is better)", ""]
        md += ["| Method | " + " | ".join(REGIONS) + " |", "|---|" + "---|" * len(REGIONS)]
        for m, r in rows.items():
            fmt = (lambda v: f"{v:+.4f}") if m == "Δ" else (lambda v: f"{v:.4f}")
            md.append(f"| {names.get(m, m)} | " + " | ".join(fmt(r[f"absrel@{k}"]) for k in REGIONS) + " |")
    atomic_write(out / "summary.md", lambda t: Path(t).write_text("\n".join(md) + "\n"))
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["dataset", "method", *ALL_COLUMNS, "sequences"])
    for m, r in rows.items():
        w.writerow([benchmark, m, *(f"{r[c]:.6f}" for c in ALL_COLUMNS), r.get("sequences", "")])
    atomic_write(out / "summary.csv", lambda t: Path(t).write_text(buf.getvalue()))
    return {"benchmark": benchmark, "rows": rows}


def _mean(values) -> float:
    v = np.array(list(values), dtype=np.float64)
    return float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
