"""Pair graphs: the same sets as upstream's make_pairs, deterministic, without its edge cases."""

from __future__ import annotations

import json
from collections import Counter

import pytest
from conftest import parity_file

from mono3r.multiview.pairs import make_pairs, max_images_for


def _cases():
    return json.loads(parity_file("dust3r", "pairs", "make_pairs.json").read_text())["cases"]


def test_against_upstream():
    checked = 0
    for case in _cases():
        n, graph, sym, pre = case["n_images"], case["scene_graph"], case["symmetrize"], case["prefilter"]
        ref = case.get("pairs")
        if ref is None:  # upstream raised (oneref-k with k >= n)
            with pytest.raises(ValueError, match="does not exist"):
                make_pairs(n, graph, sym, pre)
            checked += 1
            continue
        ours = make_pairs(n, graph, sym, pre)
        upstream = [tuple(p) for p in ref]
        if any(i == j for i, j in upstream):
            # Upstream's self-pairs for windows >= n: we clamp to the pairs of distinct images.
            assert all(i != j for i, j in ours)
            assert set(ours) == {p for p in upstream if p[0] != p[1]}
            assert len(ours) == len(set(ours))
        elif graph == "complete" or graph.startswith("oneref"):
            assert ours == upstream, (graph, n, sym, pre)  # same order too
        else:
            assert Counter(ours) == Counter(upstream), (graph, n, sym, pre)
        checked += 1
    assert checked == len(_cases()) >= 30


def test_deterministic_and_symmetric():
    a = make_pairs(7, "swin-3")
    assert a == make_pairs(7, "swin-3")
    half = len(a) // 2
    assert a[half:] == [(j, i) for i, j in a[:half]]


@pytest.mark.parametrize("bad", ["full", "swin-x", "complete-3", "oneref-1-noncyclic", ""])
def test_unknown_graph_is_a_clear_error(bad):
    with pytest.raises(ValueError, match="pair graph"):
        make_pairs(4, bad)


def test_too_few_images():
    with pytest.raises(ValueError, match="at least 2"):
        make_pairs(1)


def test_max_images_for_budget():
    assert max_images_for("complete", 90) == 10
    assert len(make_pairs(10, "complete")) == 90 and len(make_pairs(11, "complete")) > 90
