"""Cached multi-view inference: each image is encoded once (pairwise encoder and, for Mono3R,
the monocular branch), then pairs are decoded in batches. Works with a plain
:class:`~mono3r.models.PairwiseNet` (runs as DUSt3R) or a :class:`~mono3r.models.Mono3R`.

Only what global alignment needs is kept per pair: both pointmaps and confidences, float32.
"""

from __future__ import annotations

import contextlib
import time

import torch
from tqdm.auto import tqdm

from ..models import Mono3R, PairwiseNet
from .align import PairPredictions


def autocast_context(device: torch.device, dtype: str | None):
    """``dtype``: None/'fp32' (off), 'bf16' or 'fp16'."""
    if dtype in (None, "fp32"):
        return contextlib.nullcontext()
    dt = {"bf16": torch.bfloat16, "fp16": torch.float16}[dtype]
    return torch.autocast(device.type, dtype=dt)


def pair_bytes(h: int, w: int) -> int:
    """Bytes kept per pair (two pointmaps and two confidences, float32), plus alignment's copy."""
    return 2 * (2 * h * w * 4 * 4)


@torch.no_grad()
def run_pairs(
    model: PairwiseNet | Mono3R,
    images: torch.Tensor,
    pairs: list[tuple[int, int]],
    batch_size: int = 4,
    device: str | torch.device = "cpu",
    dtype: str | None = None,
    progress: bool = True,
    timings: dict | None = None,
) -> PairPredictions:
    """``images (V, 3, H, W)`` in ``[-1, 1]`` -> predictions for ``pairs`` (list of (i, j))."""
    device = torch.device(device)
    v, _, h, w = images.shape
    e = len(pairs)
    timings = {} if timings is None else timings
    model = model.to(device).eval()
    is_mono3r = isinstance(model, Mono3R)
    t0 = time.perf_counter()
    caches = []
    with autocast_context(device, dtype):
        for k in tqdm(range(0, v, batch_size), desc="encode images", disable=not progress, unit="batch"):
            chunk = images[k : k + batch_size].to(device)
            caches.append(model.encode_images(chunk) if is_mono3r else model.encode(chunk))
    cache = type(caches[0]).cat(caches) if len(caches) > 1 else caches[0]
    timings["encode"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = PairPredictions(
        edges=torch.tensor(pairs, dtype=torch.long),
        pts1=torch.empty(e, h, w, 3),
        pts2=torch.empty(e, h, w, 3),
        conf1=torch.empty(e, h, w),
        conf2=torch.empty(e, h, w),
    )
    with autocast_context(device, dtype):
        for k in tqdm(range(0, e, batch_size), desc="decode pairs", disable=not progress, unit="batch"):
            idx = out.edges[k : k + batch_size]
            a, b = idx[:, 0].to(device), idx[:, 1].to(device)
            res = model.forward_pair(cache[a], cache[b]) if is_mono3r else model.decode(cache[a], cache[b])
            sl = slice(k, k + len(idx))
            out.pts1[sl], out.pts2[sl] = res.pts1.float().cpu(), res.pts2.float().cpu()
            out.conf1[sl], out.conf2[sl] = res.conf1.float().cpu(), res.conf2.float().cpu()
    timings["decode"] = time.perf_counter() - t0
    return out
