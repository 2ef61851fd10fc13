"""Cached multi-view inference: each image is encoded once (pairwise encoder and, for Mono3R,
the monocular branch), then pairs are decoded in batches. Works with a plain
:class:`~mono3r.models.PairwiseNet` (runs as DUSt3R), a :class:`~mono3r.models.Mono3R`, or a
:class:`StagedModel` that loads each branch only for the phase that needs it.

Phases: (1) pairwise encoder over all images, (2) monocular branch over all images,
(3) decoder + heads (+ refiner) over all pairs. Only what global alignment needs is kept per
pair: both pointmaps and confidences, float32 (or float16: ``pair_dtype``), in memory or in a
resumable on-disk cache (:mod:`mono3r.multiview.cache`).
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn
from tqdm.auto import tqdm

from ..models import ImageCache, Mono3R, MonoPrediction, PairwiseEncoding, PairwiseNet, Refiner
from ..models.layers.precision import half_precision_compute
from ..models.memory import activations_in_heap, return_memory_to_os, weights_in_own_pages
from ..models.mono3r import decode_and_refine, monocular_prediction
from .align import PairPredictions
from .cache import InferenceCache


@dataclass
class StagedModel:
    """A model whose branches :func:`run_pairs` loads one phase at a time, so peak memory is
    the largest phase, not the whole model (full-size Mono3R in float32: 3.55 GB of weights;
    MoGe ViT-L 1.26 GB, the pairwise network 2.28 GB, its decoder + heads 1.1 GB).

    Order: ``load_monocular() -> MoGe`` (None: DUSt3R alone), run on every image, dropped;
    ``load_pairwise() -> PairwiseNet``, its encoder weights released once every image is
    encoded; then ``prepare_decode(pairwise) -> PairwiseNet`` if given (conversions only the
    pairs need, made once the encoder's memory is free: the heads' Winograd convs hold 4x their
    weights); ``load_refiner(pairwise, mono_feature_dim) -> Refiner`` for the pairs. Loaders
    must return modules nothing else refers to (else their memory cannot be returned).
    """

    load_pairwise: Callable[[], PairwiseNet]
    load_monocular: Callable[[], nn.Module] | None = None
    load_refiner: Callable[[PairwiseNet, int], Refiner] | None = None
    prepare_decode: Callable[[PairwiseNet], PairwiseNet] | None = None


def autocast_context(device: torch.device, dtype: str | None):
    """``dtype``: None/'fp32' (off), 'bf16' or 'fp16'."""
    if dtype in (None, "fp32"):
        return contextlib.nullcontext()
    dt = {"bf16": torch.bfloat16, "fp16": torch.float16}[dtype]
    stack = contextlib.ExitStack()
    stack.enter_context(torch.autocast(device.type, dtype=dt))
    stack.enter_context(half_precision_compute(device, dt))
    return stack


PAIR_DTYPES = {"fp32": torch.float32, "fp16": torch.float16}
# float16 holds values up to 65504; DUSt3R confidences (1 + exp(c)) can exceed that.
FP16_MAX = 65504.0


def pair_bytes(h: int, w: int, pair_dtype: str = "fp32") -> int:
    """Bytes kept per pair (two pointmaps and two confidences in ``pair_dtype``), plus alignment's
    per-view copy (16 bytes per slot and pixel, whatever ``pair_dtype``)."""
    item = PAIR_DTYPES[pair_dtype].itemsize
    return 2 * h * w * 4 * item + 2 * h * w * 16


@torch.no_grad()
def run_pairs(
    model: PairwiseNet | Mono3R | StagedModel,
    images: torch.Tensor,
    pairs: list[tuple[int, int]] | Callable[[PairwiseEncoding], list[tuple[int, int]]],
    batch_size: int = 2,
    device: str | torch.device = "cpu",
    dtype: str | None = None,
    progress: bool = True,
    timings: dict | None = None,
    pair_dtype: str = "fp32",
    cache: InferenceCache | None = None,
) -> PairPredictions:
    """``images (V, 3, H, W)`` in ``[-1, 1]`` -> predictions for ``pairs`` (list of (i, j)), or
    for the pairs ``pairs(encoding)`` returns once every image is encoded (a retrieval graph).

    ``pair_dtype`` ``fp16`` holds the predictions in float16 (half the bytes; confidences
    clamped to float16's largest value); ``dtype`` is the compute precision. With ``cache``
    (:class:`~mono3r.multiview.cache.InferenceCache`), encodings and pair predictions are
    written as they are made and read back instead of recomputed: a killed run resumes.

    The pairs are decoded with large activations kept in the heap
    (:func:`~mono3r.models.memory.activations_in_heap`)."""
    device = torch.device(device)
    v, _, h, w = images.shape
    timings = {} if timings is None else timings
    if pair_dtype not in PAIR_DTYPES:
        raise ValueError(f"pair_dtype {pair_dtype!r}: expected one of {sorted(PAIR_DTYPES)}")
    store = PAIR_DTYPES[pair_dtype]
    staged = isinstance(model, StagedModel)
    if staged and (model.load_monocular is None) != (model.load_refiner is None):
        raise ValueError("a StagedModel needs both load_monocular and load_refiner, or neither (DUSt3R alone)")
    chunks = [images[k : k + batch_size].to(device) for k in range(0, v, batch_size)]

    def load(name: str, fn, *args):
        t0 = time.perf_counter()
        with weights_in_own_pages():
            module = fn(*args)
        timings[f"load {name}"] = time.perf_counter() - t0
        return module.to(device).eval()

    # 1. monocular branch (Mono3R only), every image
    mono, mono_dim = None, 0
    cached = cache.load_encodings() if cache is not None else None
    if cached is not None:
        encoding, mono = cached
        mono_dim = 0 if mono is None else mono.feature.shape[1]
    elif (staged and model.load_monocular is not None) or isinstance(model, Mono3R):
        monocular = load("monocular", model.load_monocular) if staged else model.monocular.to(device).eval()
        mono_dim = Mono3R.mono_feature_dim(monocular)
        t0 = time.perf_counter()
        with autocast_context(device, dtype):
            bar = tqdm(chunks, desc="monocular", disable=not progress, unit="batch")
            mono = MonoPrediction.cat([monocular_prediction(monocular, c) for c in bar])
        del monocular
        if staged:
            return_memory_to_os()
        timings["monocular"] = time.perf_counter() - t0

    # 2. pairwise encoder, every image
    if staged:
        pairwise = load("pairwise", model.load_pairwise)
    else:
        pairwise = (model.pairwise if isinstance(model, Mono3R) else model).to(device).eval()
    t0 = time.perf_counter()
    if cached is None:
        with autocast_context(device, dtype):
            bar = tqdm(chunks, desc="encode images", disable=not progress, unit="batch")
            encoding = PairwiseEncoding.cat([pairwise.encode(c) for c in bar])
        if cache is not None:
            cache.save_encodings(encoding, mono)
    if staged:
        pairwise.release_encoder_()
        return_memory_to_os()
    timings["encode"] = time.perf_counter() - t0
    if callable(pairs):
        pairs = pairs(encoding)
    if staged and model.prepare_decode is not None:
        t0 = time.perf_counter()
        with weights_in_own_pages():
            pairwise = model.prepare_decode(pairwise)
        timings["prepare decode"] = time.perf_counter() - t0

    # 3. pairs
    refiner = None
    per_image: PairwiseEncoding | ImageCache = encoding
    if mono is not None:
        refiner = load("refiner", model.load_refiner, pairwise, mono_dim) if staged else model.refiner.to(device).eval()
        # the refiner reads the mono features in its own precision: cast once, not per pair
        mono = MonoPrediction(mono.points, mono.valid, mono.feature.to(refiner.dtype))
        per_image = ImageCache(images.to(device), encoding, mono)
    t0 = time.perf_counter()
    e = len(pairs)
    edges = torch.tensor(pairs, dtype=torch.long).reshape(-1, 2)
    if cache is not None:
        files = cache.open_pairs(pairs, h, w, store)
        done = files.pop("done")
        out = PairPredictions(edges=edges, **files)
    else:
        done = None
        out = PairPredictions(
            edges=edges,
            pts1=torch.empty(e, h, w, 3, dtype=store),
            pts2=torch.empty(e, h, w, 3, dtype=store),
            conf1=torch.empty(e, h, w, dtype=store),
            conf2=torch.empty(e, h, w, dtype=store),
        )
    conf_max = FP16_MAX if store == torch.float16 else float("inf")
    # Only here: the heap's free memory stays mapped while active, which the loads above must not
    # see, and MoGe's maps at 224 px batches stay below glibc's 32 MiB anyway.
    with autocast_context(device, dtype), activations_in_heap():
        for k in tqdm(range(0, e, batch_size), desc="decode pairs", disable=not progress, unit="batch"):
            if done is not None and bool(done[k : k + batch_size].all()):
                continue  # decoded by an earlier run into the cache
            idx = out.edges[k : k + batch_size]
            a, b = idx[:, 0].to(device), idx[:, 1].to(device)
            if refiner is not None:
                res = decode_and_refine(pairwise, refiner, per_image[a], per_image[b])
            else:
                res = pairwise.decode(per_image[a], per_image[b])
            sl = slice(k, k + len(idx))
            out.pts1[sl], out.pts2[sl] = res.pts1.float().cpu(), res.pts2.float().cpu()
            out.conf1[sl] = res.conf1.float().clamp(max=conf_max).cpu()
            out.conf2[sl] = res.conf2.float().clamp(max=conf_max).cpu()
            if cache is not None:
                cache.mark_done(sl.start, sl.start + len(idx))
    timings["decode"] = time.perf_counter() - t0
    return out


def distributed_world() -> tuple[int, int]:
    """``(rank, world size)`` of a torchrun launch (``(0, 1)`` otherwise)."""
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))


def run_pairs_distributed(model, images: torch.Tensor, pairs, **kwargs) -> PairPredictions | None:
    """:func:`run_pairs` with the pairs split over the ranks of a torchrun launch (gloo on CPU,
    nccl on CUDA): each rank predicts a contiguous share, rank 0 gathers them all in pair order
    and returns them; the other ranks return None. Every rank computes the per-image work
    (monocular branch, encodings) itself. One process: :func:`run_pairs` unchanged."""
    rank, world = distributed_world()
    if world == 1:
        return run_pairs(model, images, pairs, **kwargs)
    import torch.distributed as dist

    device = torch.device(kwargs.get("device", "cpu"))
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")

    def share(all_pairs):
        k, r = divmod(len(all_pairs), world)
        bounds = [i * k + min(i, r) for i in range(world + 1)]
        return all_pairs[bounds[rank] : bounds[rank + 1]], bounds

    bounds = []

    def mine(encoding):  # a retrieval graph is only known once the images are encoded
        all_pairs = pairs(encoding) if callable(pairs) else pairs
        part, b = share(all_pairs)
        bounds[:] = b
        return part

    pred = run_pairs(model, images, mine, **kwargs)
    e_max = max(b - a for a, b in zip(bounds[:-1], bounds[1:]))
    fields = ("pts1", "pts2", "conf1", "conf2")
    gathered = {}
    for name in (*fields, "edges"):
        t = getattr(pred, name)
        padded = torch.zeros((e_max, *t.shape[1:]), dtype=t.dtype)
        padded[: len(t)] = t
        if device.type == "cuda":
            padded = padded.to(device)
        parts = [torch.empty_like(padded) for _ in range(world)] if rank == 0 else None
        dist.gather(padded, parts, dst=0)
        if rank == 0:
            gathered[name] = torch.cat([p[: b - a].cpu() for p, a, b in zip(parts, bounds[:-1], bounds[1:])])
    # No rank leaves while another may still be talking to it; a rank that exits with its gloo
    # connections open can abort at interpreter shutdown (seen once: SIGABRT of rank 1). The
    # group stays up for further calls; every rank closes it when its command ends (cli.main).
    dist.barrier()
    if rank != 0:
        return None
    return PairPredictions(edges=gathered["edges"], **{k: gathered[k] for k in fields})
