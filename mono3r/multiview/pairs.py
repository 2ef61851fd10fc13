"""Pair graphs over ``n`` images: which (view 1, view 2) pairs go through the network.

Graphs (DUSt3R's names): ``complete``; ``swin-k`` (each image with the next ``k``, cyclic) and
``swin-k-noncyclic``; ``logwin-k`` (offsets 1, 2, 4, ..., 2^(k-1)) and ``logwin-k-noncyclic``;
``oneref-i`` (image ``i`` with every other). A bare ``swin``/``logwin`` means ``k = 3``, a bare
``oneref`` means ``i = 0``. ``symmetrize`` appends every pair reversed. ``retrieval-k`` is for
unordered collections: each image with its ``k`` most similar by a global descriptor of its
encoder tokens, plus a maximum spanning tree that keeps the graph connected
(:func:`retrieval_pairs`; it needs the images, so :func:`make_pairs` does not build it).

The pair *sets* equal upstream's; the order is deterministic (upstream iterates a Python set
for ``swin``/``logwin``): ``complete`` keeps upstream's ``(i, j), i > j`` order; windows are
sorted ``(i, j), i < j``. Where upstream misbehaves we are explicit:
- a cyclic window ``k >= n`` would pair images with themselves: ``k`` is clamped to ``n - 1``
  (the complete graph), and offsets that wrap onto the same image are dropped;
- ``oneref-i`` with ``i >= n`` raises a ValueError naming the graph.
Optional ``prefilter``: ``seqN`` keeps ``|i - j| <= N``, ``cycN`` the cyclic distance ``<= N``.
"""

from __future__ import annotations

import math
import re

import torch

Pair = tuple[int, int]


def _window(n: int, offsets: list[int], cyclic: bool) -> list[Pair]:
    pairs = set()
    for i in range(n):
        for off in offsets:
            j = i + off
            if not cyclic and j >= n:
                continue
            j %= n
            if j != i:
                pairs.add((min(i, j), max(i, j)))
    return sorted(pairs)


def make_pairs(n: int, graph: str = "complete", symmetrize: bool = True, prefilter: str | None = None) -> list[Pair]:
    """Index pairs ``(view1, view2)`` for ``n`` images."""
    if n < 2:
        raise ValueError(f"a pair graph needs at least 2 images, got {n}")
    m = re.fullmatch(r"(complete|swin|logwin|oneref)(?:-(\d+))?(-noncyclic)?", graph)
    if not m or (m.group(1) in ("complete", "oneref") and m.group(3)) or (m.group(1) == "complete" and m.group(2)):
        if is_retrieval(graph):
            raise ValueError(f"pair graph {graph!r} is built from image descriptors: use retrieval_pairs")
        raise ValueError(
            f"unknown pair graph {graph!r}: expected complete, swin-K[-noncyclic], logwin-K[-noncyclic], oneref-I "
            "or retrieval-K"
        )
    kind, num, cyclic = m.group(1), m.group(2), not m.group(3)
    if kind == "complete":
        pairs = [(i, j) for i in range(n) for j in range(i)]
    elif kind == "swin":
        k = int(num) if num else 3
        if k < 1:
            raise ValueError(f"pair graph {graph!r}: window must be >= 1")
        pairs = _window(n, list(range(1, min(k, n - 1) + 1)), cyclic)
    elif kind == "logwin":
        k = int(num) if num else 3
        if k < 1:
            raise ValueError(f"pair graph {graph!r}: window must be >= 1")
        pairs = _window(n, [2**i for i in range(k)], cyclic)
    else:
        ref = int(num) if num else 0
        if ref >= n:
            raise ValueError(f"pair graph {graph!r}: reference image {ref} does not exist among {n} images")
        pairs = [(ref, j) for j in range(n) if j != ref]
    if prefilter:
        pm = re.fullmatch(r"(seq|cyc)(\d+)", prefilter)
        if not pm:
            raise ValueError(f"unknown prefilter {prefilter!r}: expected seqN or cycN")
        k = int(pm.group(2))
        if pm.group(1) == "seq":
            pairs = [p for p in pairs if abs(p[0] - p[1]) <= k]
        else:
            pairs = [p for p in pairs if min(abs(p[0] - p[1]), n - abs(p[0] - p[1])) <= k]
    if symmetrize:
        pairs = pairs + [(j, i) for i, j in pairs]
    return pairs


def max_images_for(graph: str, num_pairs: int) -> int:
    """The largest ``n`` whose symmetrized ``graph`` has at most ``num_pairs`` pairs."""
    n = 2
    while len(make_pairs(n + 1, graph)) <= num_pairs and n < 100000:
        n += 1
    return n if len(make_pairs(n, graph)) <= num_pairs else 1


RETRIEVAL = re.compile(r"retrieval-(\d+)")


def is_retrieval(graph: str) -> bool:
    """Whether ``graph`` (``retrieval-K``) is built from image descriptors (:func:`retrieval_pairs`)."""
    return RETRIEVAL.fullmatch(graph) is not None


def image_descriptors(tokens: torch.Tensor) -> torch.Tensor:
    """A global descriptor per image from its encoder tokens ``(V, N, C)``: the mean of the
    L2-normalised tokens, L2-normalised -> ``(V, C)``. Cosine similarity of two descriptors is
    then the mean similarity of all token pairs across the two images."""
    t = torch.nn.functional.normalize(tokens.float(), dim=-1).mean(1)
    return torch.nn.functional.normalize(t, dim=-1)


def retrieval_pairs(descriptors: torch.Tensor, k: int, symmetrize: bool = True) -> list[Pair]:
    """Pairs for an unordered collection: each image with its ``k`` most similar images
    (cosine similarity of ``descriptors (V, C)``), plus the maximum spanning tree of the
    similarity graph, whose long-range links keep the graph connected whatever ``k``."""
    n = len(descriptors)
    if n < 2:
        raise ValueError(f"a pair graph needs at least 2 images, got {n}")
    if k < 1:
        raise ValueError(f"retrieval-{k}: K must be >= 1")
    sim = (descriptors @ descriptors.T).double()
    sim.fill_diagonal_(-math.inf)
    edges = set()
    for i, row in enumerate(sim):
        for j in row.topk(min(k, n - 1)).indices.tolist():
            edges.add((max(i, j), min(i, j)))
    # Prim's maximum spanning tree
    inside = torch.zeros(n, dtype=torch.bool)
    inside[0] = True
    best, parent = sim[0].clone(), torch.zeros(n, dtype=torch.long)
    for _ in range(n - 1):
        cand = torch.where(inside, torch.full_like(best, -math.inf), best)
        j = int(cand.argmax())
        i = int(parent[j])
        edges.add((max(i, j), min(i, j)))
        inside[j] = True
        better = sim[j] > best
        best = torch.where(better, sim[j], best)
        parent = torch.where(better, torch.full_like(parent, j), parent)
    pairs = sorted(edges)
    if symmetrize:
        pairs = pairs + [(j, i) for i, j in pairs]
    return pairs
