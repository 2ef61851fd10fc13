"""The retrieval pair graph for unordered collections."""

from __future__ import annotations

import numpy as np
import PIL.Image
import pytest
import torch
from conftest import tiny_checkpoint_args

from mono3r.cli import main
from mono3r.multiview.pairs import image_descriptors, make_pairs, retrieval_pairs


def test_neighbours_by_similarity_and_always_connected():
    # two clusters of near-identical descriptors: k-NN alone would leave them apart
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(1, 16, generator=g), torch.randn(1, 16, generator=g)
    d = torch.cat([a + 0.01 * torch.randn(4, 16, generator=g), b + 0.01 * torch.randn(4, 16, generator=g)])
    d = torch.nn.functional.normalize(d, dim=-1)
    pairs = retrieval_pairs(d, 2)
    undirected = {(max(i, j), min(i, j)) for i, j in pairs}
    assert set(pairs) == undirected | {(j, i) for i, j in undirected}
    within = [p for p in undirected if (p[0] < 4) == (p[1] < 4)]
    across = [p for p in undirected if (p[0] < 4) != (p[1] < 4)]
    assert len(across) == 1 and len(within) >= 6  # the tree's one long-range link joins the clusters
    seen, todo = {0}, [0]  # connected
    while todo:
        i = todo.pop()
        for j in {q for p in undirected if i in p for q in p} - seen:
            seen.add(j)
            todo.append(j)
    assert seen == set(range(8))
    with pytest.raises(ValueError, match="retrieval_pairs"):
        make_pairs(8, "retrieval-3")


def test_descriptor_is_mean_token_similarity():
    t = torch.randn(3, 10, 8, dtype=torch.float64)
    d = image_descriptors(t)
    n = torch.nn.functional.normalize(t.float(), dim=-1)
    mean_sim = (n[0] @ n[1].T).mean() / (n[0].mean(0).norm() * n[1].mean(0).norm())
    assert torch.allclose(d[0] @ d[1], mean_sim, atol=1e-5)


def test_reconstruct_with_a_retrieval_graph(tmp_path):
    src = tmp_path / "photos"
    src.mkdir()
    yy, xx = np.mgrid[0:48, 0:64]
    for k in range(5):
        img = np.stack([np.sin(xx / 7 + k) * 120 + 128, np.cos(yy / 5 - k) * 120 + 128, (xx + 3 * k) % 255], -1)
        PIL.Image.fromarray(img.astype(np.uint8)).save(src / f"im{k}.png")
    out = tmp_path / "out"
    args = ["reconstruct", str(src), *tiny_checkpoint_args(), "--size", "64", "--graph", "retrieval-2"]
    assert main([*args, "--out", str(out), "--quiet", "--min-conf", "1"]) == 0
    from mono3r.io.scene import Scene

    info = Scene.load(out / "scene.npz").info
    assert info["graph"] == "retrieval-2" and 2 * 4 <= info["pairs"] <= 2 * 3 * 5
