"""Global alignment on synthetic pairs made from known depth and poses."""

from __future__ import annotations

import math

import pytest
import roma
import torch

from mono3r.geometry import pairs_from_ground_truth, umeyama
from mono3r.multiview import PairPredictions, global_align, make_pairs


def _scene(n=5, h=24, w=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    f = 30.0
    K = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]], dtype=torch.float64).expand(n, 3, 3).clone()
    c2w = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    for v in range(n):
        ang = math.radians(-30 + 60 * v / (n - 1))
        c2w[v, :3, :3] = roma.rotvec_to_rotmat(torch.tensor([0.05 * v, ang, 0.02], dtype=torch.float64))
        c2w[v, :3, 3] = torch.tensor([2 * math.sin(ang), 0.1 * v, -2 * math.cos(ang) + 2])
    yy, xx = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    depth = torch.stack(
        [3 + torch.sin(4 * xx + v) + 0.5 * torch.cos(3 * yy) + 0.2 * torch.rand(h, w, generator=g) for v in range(n)]
    ).double()
    return depth, K, c2w


def _pairs(depth, K, c2w, noise=0.0, seed=0, graph="complete"):
    edges = make_pairs(len(depth), graph)
    g = torch.Generator().manual_seed(seed + 1)
    scales = 0.5 + 1.5 * torch.rand(len(edges), generator=g, dtype=torch.float64)
    p1, p2 = pairs_from_ground_truth(depth, K, c2w, edges, scales, noise=noise, seed=seed)
    c = 1 + torch.rand(p1.shape[:-1], generator=g).float() * 3
    c2 = 1 + torch.rand(p1.shape[:-1], generator=g).float() * 3
    return PairPredictions(torch.tensor(edges), p1.float(), p2.float(), c, c2)


def _pose_errors(res, c2w):
    """Max relative-rotation error over camera pairs (deg, gauge-free), max camera-centre error
    after a Sim(3) fit of the centres, and that fit's scale."""
    est = res.cam2world.double()
    n = len(c2w)
    i, j = torch.triu_indices(n, n, 1)
    rel_gt = c2w[i, :3, :3].transpose(1, 2) @ c2w[j, :3, :3]
    rel_est = est[i, :3, :3].transpose(1, 2) @ est[j, :3, :3]
    rot = torch.rad2deg(roma.rotmat_to_rotvec(rel_gt.transpose(1, 2) @ rel_est).norm(dim=-1))
    sim = umeyama(est[:, :3, 3], c2w[:, :3, 3])
    cerr = (sim.apply(est[:, :3, 3]) - c2w[:, :3, 3]).norm(dim=-1).max()
    return rot.max().item(), cerr.item(), sim.s.item()


@pytest.mark.parametrize("graph", ["complete", "swin-2", "oneref-0"])
def test_exact_pairs_recover_poses_and_focal(graph):
    depth, K, c2w = _scene()
    pairs = _pairs(depth, K, c2w, graph=graph)
    res = global_align(pairs, iters=10)
    rot, cerr, s = _pose_errors(res, c2w)
    assert rot < 0.1
    assert cerr < 1e-3 * 2
    assert ((res.focals.double() - 30).abs() / 30).max() < 1e-3
    # depth is right up to the global scale
    torch.testing.assert_close(res.depth.double() * s, depth, rtol=1e-3, atol=1e-3)
    assert res.history[-1]["loss"] < 1e-3
    # each pair's fitted scale is its true scale, up to the one global gauge
    g = torch.Generator().manual_seed(1)
    true = 0.5 + 1.5 * torch.rand(len(pairs.edges), generator=g, dtype=torch.float64)
    ratio = res.edge_scale.double() / true
    assert (ratio / ratio.mean() - 1).abs().max() < 1e-3


def test_noise_and_an_outlier_pair_degrade_gracefully():
    depth, K, c2w = _scene(n=6, seed=3)
    pairs = _pairs(depth, K, c2w, noise=0.01, seed=3)
    clean_rot, clean_c, _ = _pose_errors(global_align(pairs, iters=10), c2w)
    assert clean_rot < 0.5 and clean_c < 0.02, (clean_rot, clean_c)
    # corrupt one pair in both directions: rotate its second view by 20 degrees
    R = roma.rotvec_to_rotmat(torch.tensor([0.0, math.radians(20), 0.0]))
    for e, (i, j) in enumerate(pairs.edges.tolist()):
        if {i, j} == {1, 4}:
            pairs.pts2[e] = pairs.pts2[e] @ R.T
    rot, cerr, _ = _pose_errors(global_align(pairs, iters=10), c2w)
    assert rot < 2.0 and cerr < 0.1, (rot, cerr)
    rot_l2, _, _ = _pose_errors(global_align(pairs, iters=10, robust=False), c2w)
    assert rot <= rot_l2 + 1e-6  # the robust objective suffers less from the outlier pair


def test_known_focals_and_poses_are_kept():
    depth, K, c2w = _scene(seed=5)
    pairs = _pairs(depth, K, c2w, noise=0.005, seed=5)
    res = global_align(pairs, iters=3, known_focals=torch.full((5,), 30.0), known_cam2world=c2w.float())
    assert torch.equal(res.focals, torch.full((5,), 30.0))
    torch.testing.assert_close(res.cam2world, c2w.float())
    assert (res.depth.double() - depth).abs().max() / depth.max() < 0.05  # metric depth from metric poses


def test_min_conf_and_disconnected_graph():
    depth, K, c2w = _scene()
    pairs = _pairs(depth, K, c2w)
    keep = [e for e, (i, j) in enumerate(pairs.edges.tolist()) if 4 not in (i, j)]
    sub = pairs.select(keep)
    assert sub.edges.tolist() == [pairs.edges.tolist()[e] for e in keep]
    assert torch.equal(sub.conf2, pairs.conf2[keep]) and torch.equal(sub.pts1, pairs.pts1[keep])
    with pytest.raises(ValueError, match="appear in no pair"):
        global_align(sub, n_views=5)
    res = global_align(pairs, iters=2, min_conf=2.0)
    assert torch.isfinite(res.pts3d).all()


def test_known_focals_only_and_known_poses_only():
    depth, K, c2w = _scene(seed=7)
    pairs = _pairs(depth, K, c2w, seed=7)
    res = global_align(pairs, iters=10, known_focals=torch.full((5,), 30.0))
    rot, cerr, _ = _pose_errors(res, c2w)
    assert torch.equal(res.focals, torch.full((5,), 30.0)) and rot < 0.1 and cerr < 2e-3
    res = global_align(pairs, iters=10, known_cam2world=c2w.float())
    torch.testing.assert_close(res.cam2world, c2w.float())
    assert ((res.focals.double() - 30).abs() / 30).max() < 1e-3
    assert (res.depth.double() - depth).abs().max() / depth.max() < 1e-3


def test_camera_step_recovers_pose_and_focal_and_skips_empty_views():
    """The Levenberg-Marquardt camera block: exact targets from a known camera are recovered
    from a perturbed start; a view without weight keeps its camera."""
    from mono3r.multiview.align import _fit_cameras

    g = torch.Generator().manual_seed(0)
    v, h, w, f = 3, 12, 16, 20.0
    u, r = torch.meshgrid(torch.arange(w) + 0.5 - w / 2, torch.arange(h) + 0.5 - h / 2, indexing="xy")
    a, b = u.flatten().repeat(v, 1), r.flatten().repeat(v, 1)
    depth = 3 + torch.rand(v, h * w, generator=g)
    R = roma.rotvec_to_rotmat(0.3 * torch.randn(v, 3, generator=g))
    t = torch.randn(v, 3, generator=g)
    cam = torch.stack([depth * a / f, depth * b / f, depth], 1)
    Y = R @ cam + t[:, :, None]
    W = torch.ones(v, h * w)
    W[2] = 0
    R0 = R @ roma.rotvec_to_rotmat(torch.full((v, 3), 0.02))
    R1, t1, f1, d1 = _fit_cameras(Y, W, a, b, R0, t + 0.05, torch.full((v,), 23.0), 10, True, True, (2.0, 400.0))
    torch.testing.assert_close(R1[:2], R[:2], atol=1e-4, rtol=0)
    torch.testing.assert_close(t1[:2], t[:2], atol=1e-3, rtol=0)
    torch.testing.assert_close(f1[:2], torch.full((2,), f), atol=1e-2, rtol=0)
    torch.testing.assert_close(d1[:2], depth[:2], atol=1e-3, rtol=0)
    assert torch.equal(R1[2], R0[2]) and torch.equal(f1[2], torch.tensor(23.0))


def test_float16_predictions_align_like_float32():
    depth, K, c2w = _scene(n=6)
    pairs = _pairs(depth, K, c2w, noise=0.01, graph="swin-2")
    half = PairPredictions(pairs.edges, pairs.pts1.half(), pairs.pts2.half(), pairs.conf1.half(), pairs.conf2.half())
    ref, res = global_align(pairs, iters=10), global_align(half, iters=10)
    rot_ref, cerr_ref, _ = _pose_errors(ref, c2w)
    rot, cerr, _ = _pose_errors(res, c2w)
    # float16 rounding (~5e-4 relative) is far below the 1 % noise: the poses barely move
    assert abs(rot - rot_ref) < 0.05 and rot < 1.0
    f_ref, f = ref.focals.double(), res.focals.double()
    assert ((f - f_ref).abs() / f_ref).max() < 2e-3
    assert res.pts3d.dtype == torch.float32 and torch.isfinite(res.pts3d).all()


@pytest.mark.parametrize("stride", [2, 3])
def test_strided_alignment_is_exact_on_exact_pairs(stride):
    depth, K, c2w = _scene(n=5)
    K[:, 0, 2], K[:, 1, 2] = 14.0, 13.0  # principal point off centre: the grid offsets must use it
    pairs = _pairs(depth, K, c2w, graph="swin-2")
    pp = K[:, :2, 2].float()
    res = global_align(pairs, iters=10, principal_points=pp, stride=stride)
    assert res.depth.shape == depth.shape and res.pts3d.shape == (*depth.shape, 3)
    rot, cerr, s = _pose_errors(res, c2w)
    assert rot < 0.1 and cerr < 2e-3, (rot, cerr)
    assert ((res.focals.double() - 30).abs() / 30).max() < 1e-3
    # every pixel, not only the grid's, gets its true depth (up to the global scale)
    torch.testing.assert_close(res.depth.double() * s, depth, rtol=1e-3, atol=1e-3)
    assert torch.equal(res.K[:, :2, 2], pp)


def test_strided_alignment_with_noise_stays_close_to_full():
    depth, K, c2w = _scene(n=6, seed=4)
    pairs = _pairs(depth, K, c2w, noise=0.01, seed=4, graph="swin-2")
    rot_full, c_full, _ = _pose_errors(global_align(pairs, iters=10), c2w)
    rot, cerr, _ = _pose_errors(global_align(pairs, iters=10, stride=2), c2w)
    assert rot < rot_full + 0.3 and cerr < c_full + 0.01, (rot, rot_full, cerr, c_full)
    with pytest.raises(ValueError, match="stride"):
        global_align(pairs, stride=0)


def test_pose_graph_step_straightens_a_long_ring_of_views():
    # 24 views paired only with their 2 neighbours each way (a ring): the block steps alone move
    # a bend along the ring by about one pair per iteration.
    depth, K, c2w = _scene(n=24, h=12, w=16, seed=5)
    pairs = _pairs(depth, K, c2w, noise=0.02, seed=5, graph="swin-2")
    with_step = global_align(pairs, iters=4, tol=0)
    without = global_align(pairs, iters=4, tol=0, pose_graph=False)
    long_run = global_align(pairs, iters=60, tol=0, pose_graph=False)
    rot_with, c_with, _ = _pose_errors(with_step, c2w)
    rot_without, c_without, _ = _pose_errors(without, c2w)
    rot_long, _, _ = _pose_errors(long_run, c2w)
    assert rot_with < 0.5 * rot_without, (rot_with, rot_without)
    assert c_with < c_without, (c_with, c_without)
    # 4 iterations with the step get about as far as 60 without it
    assert rot_with < 1.5 * rot_long, (rot_with, rot_long)
    assert with_step.history[-1]["loss"] <= without.history[-1]["loss"]


def test_pose_graph_steps_are_shortened_to_the_trust_limits():
    from mono3r.multiview.align import POSE_STEP_MAX_LOG_SCALE, POSE_STEP_MAX_ROTATION, _trusted_step_factor

    radius = torch.tensor(2.0)
    xi = torch.zeros(4, 7)
    xi[0, 0] = 0.5 * POSE_STEP_MAX_ROTATION  # within every limit: kept whole
    xi[1, 1] = 3 * POSE_STEP_MAX_ROTATION  # 3x the rotation limit
    xi[2, 3:6] = torch.tensor([3.0, 4.0, 0.0])  # a shift of 5 = 2.5 radii (limit 1 radius)
    xi[3, 6] = -4 * POSE_STEP_MAX_LOG_SCALE
    f = _trusted_step_factor(xi, radius)
    torch.testing.assert_close(f, torch.tensor([1.0, 1 / 3, 1 / 2.5, 1 / 4]))


def _slot_moments(p: torch.Tensor, y: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One slot's ``(4, 5)`` moments and ``(3, 3)`` ``sum w y y^T`` (the layout of _pose_graph_step)."""
    m = torch.zeros(4, 5, dtype=torch.float64)
    yy2 = y.square().sum(1)
    m[:3, :3] = (w[:, None] * p).T @ y
    m[:3, 3], m[:3, 4] = (w[:, None] * p).sum(0), (w[:, None] * p * yy2[:, None]).sum(0)
    m[3, :3], m[3, 3], m[3, 4] = (w[:, None] * y).sum(0), w.sum(), (w * yy2).sum()
    return m, (w[:, None] * y).T @ y


def test_pose_graph_step_survives_a_pair_without_weight():
    # Three views in a triangle; pair 2's points all lost their weight (as a diverging
    # alignment's IRLS weights can): its block is zero, and the step stays finite and leaves it.
    from mono3r.multiview.align import _edge_sims, _pose_graph_step

    g = torch.Generator().manual_seed(0)
    edges = torch.tensor([[0, 1], [1, 2], [2, 0]])
    moments, yy = torch.zeros(3, 2, 4, 5, dtype=torch.float64), torch.zeros(3, 2, 3, 3, dtype=torch.float64)
    for e in range(3):
        for half in range(2):
            y = torch.randn(50, 3, generator=g, dtype=torch.float64)
            p = 1.1 * y + 0.01 * torch.randn(50, 3, generator=g, dtype=torch.float64)
            w = torch.full((50,), 0.0 if e == 2 else 1.0, dtype=torch.float64)
            moments[e, half], yy[e, half] = _slot_moments(p, y, w)
    sims = _edge_sims(moments.sum(1))
    xi_v, xi_e = _pose_graph_step(moments, yy, edges, sims, n_views=3, fixed=0)
    assert torch.isfinite(xi_v).all() and torch.isfinite(xi_e).all()
    assert xi_v[0].abs().max() == 0  # the gauge view is held
    assert xi_e[2].abs().max() < 1e-6  # nothing pulls the weightless pair anywhere


def test_iterations_stop_when_the_loss_stops_changing():
    depth, K, c2w = _scene(n=6, seed=3)
    pairs = _pairs(depth, K, c2w, noise=0.01, seed=3)
    res = global_align(pairs, iters=50)
    losses = [h["loss"] for h in res.history]
    assert len(losses) < 50
    assert abs(losses[-2] - losses[-1]) <= 1e-5 * losses[-1]
    assert all(abs(a - b) > 1e-5 * b for a, b in zip(losses[:-2], losses[1:-1]))
    # tol=0 runs every iteration
    assert len(global_align(pairs, iters=12, tol=0).history) == 13


def test_auto_stride_is_one_for_small_scenes_and_two_for_large():
    from mono3r.multiview.align import AUTO_STRIDE_PIXELS, auto_stride

    assert auto_stride(10, 224, 224) == 1
    assert auto_stride(100, 224, 224) == 2
    assert auto_stride(1, 1, AUTO_STRIDE_PIXELS) == 1 and auto_stride(1, 1, AUTO_STRIDE_PIXELS + 1) == 2
    with pytest.raises(ValueError, match="'auto'"):
        global_align(_pairs(*_scene()), stride="two")
