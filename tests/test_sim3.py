"""Umeyama Sim(3): exactness, degenerate inputs, gradients and parity with public references."""

from __future__ import annotations

import json

import numpy as np
import pytest
import roma
import torch
from conftest import parity_file

from mono3r.geometry import umeyama


def _random_sim3(b, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    R = roma.random_rotmat(b, dtype=dtype)
    s = torch.rand(b, generator=g, dtype=dtype) * 3 + 0.2
    t = torch.randn(b, 3, generator=g, dtype=dtype)
    return s, R, t


def test_exact_on_noise_free_batched():
    x = torch.randn(4, 100, 3, dtype=torch.float64)
    s, R, t = _random_sim3(4)
    y = s[:, None, None] * x @ R.transpose(1, 2) + t[:, None]
    w = torch.rand(4, 100, dtype=torch.float64)
    es, eR, et = umeyama(x, y, w)
    torch.testing.assert_close(es, s, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(eR, R, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(et, t, rtol=1e-10, atol=1e-10)


def test_reflection_gives_proper_rotation():
    x = torch.randn(50, 3, dtype=torch.float64)
    y = x * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)  # a mirror image
    s, R, t = umeyama(x, y)
    assert torch.isclose(torch.linalg.det(R), torch.tensor(1.0, dtype=torch.float64))
    assert torch.isfinite(s) and s > 0


def test_all_zero_weights_give_identity():
    x, y = torch.randn(2, 30, 3), torch.randn(2, 30, 3)
    w = torch.zeros(2, 30)
    w[1] = 1.0
    s, R, t = umeyama(x, y, w)
    assert s[0] == 1 and torch.equal(R[0], torch.eye(3)) and torch.equal(t[0], torch.zeros(3))
    assert torch.isfinite(s[1]) and not torch.equal(R[1], torch.eye(3))


def test_single_point_is_a_translation():
    x = torch.tensor([[1.0, 2.0, 3.0]] * 5)
    y = torch.tensor([[0.0, 1.0, -1.0]] * 5)
    s, R, t = umeyama(x, y)
    assert s == 1 and torch.equal(R, torch.eye(3))
    torch.testing.assert_close(t, torch.tensor([-1.0, -1.0, -4.0]))


@pytest.mark.parametrize("kind", ["planar", "collinear"])
def test_degenerate_geometry_is_finite_and_fits(kind):
    g = torch.Generator().manual_seed(1)
    x = torch.randn(60, 3, generator=g, dtype=torch.float64)
    x[:, 2] = 0
    if kind == "collinear":
        x[:, 1] = 0
    s0, R0, t0 = _random_sim3(1)
    y = s0 * x @ R0[0].T + t0[0]
    xr = x.clone().requires_grad_(True)
    s, R, t = umeyama(xr, y)
    fit = s * xr @ R.T + t
    assert (fit - y).abs().max() < 1e-8
    fit.square().sum().backward()
    assert torch.isfinite(xr.grad).all()


def test_gradcheck_generic():
    x = torch.randn(1, 12, 3, dtype=torch.float64, requires_grad=True)
    y = torch.randn(1, 12, 3, dtype=torch.float64)
    w = torch.rand(1, 12, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: umeyama(a, y, b).s, (x, w))


def test_matches_public_references():
    d = np.load(parity_file("metrics", "pointcloud_sim3.npz"))
    e = json.loads(parity_file("metrics", "pointcloud_expected.json").read_text())
    v = d["valid"].astype(bool)
    x, y, c = (torch.from_numpy(d[k][v]) for k in ("pred_pts", "gt_pts", "conf"))
    for key, w in (("roma_unweighted_sim3", None), ("roma_conf_weighted_sim3", c)):
        s, R, t = umeyama(x, y, w)
        ref = e[key]
        assert abs(s.item() - ref["s"]) < 1e-9
        assert np.abs(R.numpy() - np.array(ref["R"])).max() < 1e-9
        assert np.abs(t.numpy() - np.array(ref["t"])).max() < 1e-9
    s, R, t = umeyama(x, y)
    ref = e["pi3_umeyama"]
    assert abs(s.item() - ref["c"]) < 1e-9 and np.abs(t.numpy() - np.array(ref["t"])).max() < 1e-9


def test_moments_solve_matches_roma_registration():
    """The split solve (our moments, roma's Procrustes) equals roma's own weighted registration."""
    g = torch.Generator().manual_seed(3)
    x = torch.randn(4, 50, 3, generator=g, dtype=torch.float64)
    y = 2.5 * x @ roma.random_rotmat(4, dtype=torch.float64).transpose(1, 2) + 0.1 * torch.randn(
        4, 50, 3, generator=g, dtype=torch.float64
    )
    w = torch.rand(4, 50, generator=g, dtype=torch.float64)
    R, t, s = roma.rigid_points_registration(x, y, weights=w, compute_scaling=True)
    ours = umeyama(x, y, w)
    torch.testing.assert_close(ours.R, R)
    torch.testing.assert_close(ours.t, t)
    torch.testing.assert_close(ours.s, s)
