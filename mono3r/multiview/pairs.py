"""Pair graphs over ``n`` images: which (view 1, view 2) pairs go through the network.

Graphs (DUSt3R's names): ``complete``; ``swin-k`` (each image with the next ``k``, cyclic) and
``swin-k-noncyclic``; ``logwin-k`` (offsets 1, 2, 4, ..., 2^(k-1)) and ``logwin-k-noncyclic``;
``oneref-i`` (image ``i`` with every other). A bare ``swin``/``logwin`` means ``k = 3``, a bare
``oneref`` means ``i = 0``. ``symmetrize`` appends every pair reversed.

The pair *sets* equal upstream's; the order is deterministic (upstream iterates a Python set
for ``swin``/``logwin``): ``complete`` keeps upstream's ``(i, j), i > j`` order; windows are
sorted ``(i, j), i < j``. Where upstream misbehaves we are explicit:
- a cyclic window ``k >= n`` would pair images with themselves: ``k`` is clamped to ``n - 1``
  (the complete graph), and offsets that wrap onto the same image are dropped;
- ``oneref-i`` with ``i >= n`` raises a ValueError naming the graph.
Optional ``prefilter``: ``seqN`` keeps ``|i - j| <= N``, ``cycN`` the cyclic distance ``<= N``.
"""

from __future__ import annotations

import re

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
        raise ValueError(
            f"unknown pair graph {graph!r}: expected complete, swin-K[-noncyclic], logwin-K[-noncyclic] or oneref-I"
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
