"""Cached multi-view inference: each image is encoded once (pairwise encoder and, for Mono3R,
the monocular branch), then pairs are decoded in batches. Works with a plain
:class:`~mono3r.models.PairwiseNet` (runs as DUSt3R), a :class:`~mono3r.models.Mono3R`, or a
:class:`StagedModel` that loads each branch only for the phase that needs it.

Phases: (1) pairwise encoder over all images, (2) monocular branch over all images,
(3) decoder + heads (+ refiner) over all pairs. Only what global alignment needs is kept per
pair: both pointmaps and confidences, float32.
"""

from __future__ import annotations

import contextlib
import gc
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn
from tqdm.auto import tqdm

from ..models import ImageCache, Mono3R, MonoPrediction, PairwiseEncoding, PairwiseNet, Refiner
from ..models.mono3r import decode_and_refine, monocular_prediction
from .align import PairPredictions


@dataclass
class StagedModel:
    """A model whose branches :func:`run_pairs` loads one phase at a time, so peak memory is
    the largest phase, not the whole model (full-size Mono3R in float32: 3.55 GB of weights;
    the pairwise network alone 2.28 GB, its decoder + heads 1.1 GB).

    ``load_pairwise() -> PairwiseNet``: loaded first; its encoder weights are released once
    every image is encoded. ``load_monocular(pairwise) -> (MoGe, Refiner)`` (None: DUSt3R
    alone): loaded after that (the pairwise network is passed for the refiner's widths); the
    monocular branch is dropped once every image has its prediction.
    Loaders must return modules nothing else refers to (else their memory cannot be returned).
    """

    load_pairwise: Callable[[], PairwiseNet]
    load_monocular: Callable[[PairwiseNet], tuple[nn.Module, Refiner]] | None = None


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
    model: PairwiseNet | Mono3R | StagedModel,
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
    timings = {} if timings is None else timings
    staged = isinstance(model, StagedModel)
    t0 = time.perf_counter()
    if staged:
        pairwise, refiner = model.load_pairwise(), None
        timings["load pairwise"] = time.perf_counter() - t0
    elif isinstance(model, Mono3R):
        pairwise, refiner = model.pairwise, model.refiner
    else:
        pairwise, refiner = model, None
    pairwise = pairwise.to(device).eval()
    chunks = [images[k : k + batch_size].to(device) for k in range(0, v, batch_size)]

    t0 = time.perf_counter()
    with autocast_context(device, dtype):
        bar = tqdm(chunks, desc="encode images", disable=not progress, unit="batch")
        encoding = PairwiseEncoding.cat([pairwise.encode(c) for c in bar])
    if staged:
        pairwise.release_encoder_()
        gc.collect()
    timings["encode"] = time.perf_counter() - t0

    cache: PairwiseEncoding | ImageCache = encoding
    if refiner is not None or (staged and model.load_monocular is not None):
        t0 = time.perf_counter()
        if staged:
            monocular, refiner = model.load_monocular(pairwise)
            timings["load monocular"] = time.perf_counter() - t0
        else:
            monocular = model.monocular
        monocular = monocular.to(device).eval()
        t0 = time.perf_counter()
        with autocast_context(device, dtype):
            bar = tqdm(chunks, desc="monocular", disable=not progress, unit="batch")
            mono = MonoPrediction.cat([monocular_prediction(monocular, c) for c in bar])
        del monocular
        gc.collect()
        cache = ImageCache(images.to(device), encoding, mono)
        refiner = refiner.to(device).eval()
        timings["monocular"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    e = len(pairs)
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
            if refiner is not None:
                res = decode_and_refine(pairwise, refiner, cache[a], cache[b])
            else:
                res = pairwise.decode(cache[a], cache[b])
            sl = slice(k, k + len(idx))
            out.pts1[sl], out.pts2[sl] = res.pts1.float().cpu(), res.pts2.float().cpu()
            out.conf1[sl], out.conf2[sl] = res.conf1.float().cpu(), res.conf2.float().cpu()
    timings["decode"] = time.perf_counter() - t0
    return out
