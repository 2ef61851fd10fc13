"""The paper-specific wiring of Mono3R, each checked on a case where cutting the wire shows:
the Sim(3) targets and weights, what reaches the refiner, what global alignment receives,
the L_pair terms, and the evaluation's perfect / known-error scores."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import tiny_checkpoints

from mono3r.eval.metrics import mean_average_accuracy, pose_metrics
from mono3r.geometry import umeyama
from mono3r.models import Mono3R
from mono3r.models.mono3r import MonoPrediction, decode_and_refine
from mono3r.multiview import global_align, make_pairs, run_pairs
from mono3r.train import pair_loss, refine_loss


@pytest.fixture(scope="module")
def model():
    m = Mono3R.from_checkpoints(**tiny_checkpoints()).eval()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():  # a refiner that does something, and depends on all of its inputs
        for p in m.refiner.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return m


def _images(seed, b=1, hw=64):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(2 * b, 3, hw, hw, generator=g) * 2 - 1


def _caches(model, seed=0):
    """Image caches of two views whose monocular inputs are crafted: view 2's mono points are a
    different shape from view 1's; each has invalid pixels holding gross outliers."""
    x = _images(seed)
    with torch.no_grad():
        c = model.encode_images(x)
    h, w = x.shape[-2:]
    g = torch.Generator().manual_seed(seed + 1)
    pts = torch.randn(2, h, w, 3, generator=g) + torch.tensor([0, 0, 4.0])
    pts[1] = pts[1] * torch.tensor([1.0, 2.0, 0.5])  # not a similarity of view 1's
    valid = torch.rand(2, h, w, generator=g) > 0.3
    pts[~valid] = 50 * torch.randn(int((~valid).sum()), 3, generator=g)  # outliers where invalid
    feat = torch.randn(2, c.mono.feature.shape[1], h, w, generator=g)
    c.mono = MonoPrediction(pts, valid, feat)
    return c[0:1], c[1:2]


def _fit(src, dst, w):
    return umeyama(src.reshape(1, -1, 3), dst.reshape(1, -1, 3), w.reshape(1, -1))


def test_each_view_is_aligned_to_its_own_pairwise_points_with_conf_times_mask(model):
    c1, c2 = _caches(model)
    with torch.no_grad():
        out = decode_and_refine(model.pairwise, model.refiner, c1, c2)
    p0 = out.iterates[0]
    for k, (c, sim, conf) in enumerate(((c1, out.sim3_1, out.conf1), (c2, out.sim3_2, out.conf2))):
        m, valid = c.mono.points, c.mono.valid
        right = _fit(m, p0[k], conf * valid)
        wrong = {
            "other view's target": _fit(m, p0[1 - k], conf * valid),
            "no mask": _fit(m, p0[k], conf),
            "no confidence": _fit(m, p0[k], valid.float()),
        }
        got = sim.apply(m)
        assert torch.allclose(got, right.apply(m), rtol=1e-4, atol=1e-4), f"view {k + 1}"
        for name, alt in wrong.items():  # the case tells the alternatives apart
            assert (alt.apply(m) - right.apply(m)).abs().max() > 1e-2, f"view {k + 1}: {name} indistinguishable"
        # aligned mono points are zero where the monocular branch says invalid
        mono = out.mono1 if k == 0 else out.mono2
        assert torch.equal(mono[~valid], torch.zeros_like(mono[~valid]))


def test_refiner_receives_the_pair_and_mono_inputs(model, monkeypatch):
    c1, c2 = _caches(model)
    seen = {}
    real = model.refiner.forward

    def spy(**kw):
        seen.update(kw)
        return real(**kw)

    monkeypatch.setattr(model.refiner, "forward", spy)
    with torch.no_grad():
        out = decode_and_refine(model.pairwise, model.refiner, c1, c2)
    assert seen["mono_feat"][0] is c1.mono.feature and seen["mono_feat"][1] is c2.mono.feature
    assert torch.equal(seen["pts"], torch.cat(out.iterates[0]))
    assert torch.equal(seen["mono"], torch.cat([out.mono1, out.mono2]))
    assert torch.equal(seen["conf"], torch.cat([out.conf1, out.conf2]))
    assert torch.equal(seen["pair_feat"][0], out.extra["feat1"])
    assert torch.equal(seen["is_ref_view"], torch.tensor([True, False]))


@pytest.mark.parametrize("field", ["feature", "points"])
def test_refined_points_depend_on_the_monocular_inputs(model, field):
    c1, c2 = _caches(model)
    with torch.no_grad():
        a = decode_and_refine(model.pairwise, model.refiner, c1, c2)
        m = c2.mono
        changed = {
            "feature": MonoPrediction(m.points, m.valid, torch.zeros_like(m.feature)),
            # a similarity of the mono points would be undone by the Sim(3) fit: bend the shape instead
            "points": MonoPrediction(m.points * torch.tensor([1.0, 1.0, 1.5]), m.valid, m.feature),
        }[field]
        c2.mono = changed
        b = decode_and_refine(model.pairwise, model.refiner, c1, c2)
    assert torch.equal(a.iterates[0][1], b.iterates[0][1])  # P^0 does not see the mono branch
    assert (a.pts2 - b.pts2).abs().max() > 1e-4


def test_hidden_state_starts_from_the_mono_feature(model, monkeypatch):
    seen = []
    real = model.refiner.gru.forward
    monkeypatch.setattr(model.refiner.gru, "forward", lambda h, x: seen.append(h) or real(h, x))
    c1, c2 = _caches(model)
    with torch.no_grad():
        decode_and_refine(model.pairwise, model.refiner, c1, c2)
    s = model.refiner.cfg.stride
    feat = torch.cat([c1.mono.feature, c2.mono.feature])
    expected = torch.tanh(torch.nn.functional.avg_pool2d(feat, s))
    assert torch.allclose(seen[0], expected, atol=1e-5)


def test_global_alignment_receives_the_refined_points(model):
    images = _images(3, b=2)
    pairs = make_pairs(4, "complete")
    with torch.no_grad():
        pred = run_pairs(model, images, pairs, progress=False)
        direct = model(images[[0]], images[[1]])
    e = pairs.index((0, 1))
    assert torch.allclose(pred.pts1[e], direct.pts1[0], atol=1e-5)
    assert (pred.pts1[e] - direct.iterates[0][0][0]).abs().max() > 1e-3  # P^N, not P^0
    # and alignment follows: shifting every refined pointmap moves the world points
    res = global_align(pred, n_views=4, iters=3)
    scaled = type(pred)(pred.edges, pred.pts1 * 2, pred.pts2 * 2, pred.conf1, pred.conf2)
    res2 = global_align(scaled, n_views=4, iters=3)
    assert not torch.allclose(res.pts3d, res2.pts3d)


def test_pair_loss_terms_by_hand():
    gt = torch.tensor([[[[1.0, 0, 2], [0, 1, 2]]]])  # (1, 1, 2, 3)
    pred = gt * 3  # the same after normalisation
    valid = torch.ones(1, 1, 2, dtype=torch.bool)
    conf = torch.full((1, 1, 2), 2.0)
    # perfect regression: only -alpha log w remains, per view, summed over the two views
    assert pair_loss(pred, pred, conf, conf, gt, gt, valid, valid, alpha=0.2).item() == pytest.approx(
        2 * -0.2 * np.log(2.0)
    )
    off = pred.clone()
    off[..., 0, 0, 0] += 3 * 0.1 * np.sqrt(5)  # moves one point by 0.1 * mean norm (sqrt 5)
    lp = pair_loss(off, pred, conf, conf, gt, gt, valid, valid, alpha=0.2).item()
    pts = off[0, 0]
    z = pts.norm(dim=-1).sum() / 4 + pred[0, 0].norm(dim=-1).sum() / 4  # both views' mean norm
    ref = gt[0, 0] / (gt[0, 0].norm(dim=-1).mean())
    err1 = (pts / z - ref).norm(dim=-1).mean().item()
    err2 = (pred[0, 0] / z - ref).norm(dim=-1).mean().item()
    assert lp == pytest.approx(2.0 * (err1 + err2) - 2 * 0.2 * np.log(2.0), rel=1e-5)


def test_refine_loss_weights_later_iterations_more():
    gt = torch.rand(1, 2, 2, 3) + torch.tensor([0, 0, 2.0])
    valid = torch.ones(1, 2, 2, dtype=torch.bool)
    bad = gt.clone()
    bad[0, 0, 0] *= 2
    one_bad_first = refine_loss([(bad, gt), (gt, gt)], gt, gt, valid, valid)[0]
    one_bad_last = refine_loss([(gt, gt), (bad, gt)], gt, gt, valid, valid)[0]
    assert one_bad_last.item() == pytest.approx(one_bad_first.item() / 0.9, rel=1e-6)


def test_pose_metrics_perfect_and_known_error():
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    gt = np.tile(np.eye(4), (5, 1, 1))
    gt[:, :3, :3] = Rotation.random(5, random_state=0).as_matrix()
    gt[:, :3, 3] = rng.normal(size=(5, 3))
    perfect = pose_metrics(gt, gt)
    assert all(v == 1.0 for v in perfect.values())
    pred = gt.copy()
    pred[0, :3, :3] = pred[0, :3, :3] @ Rotation.from_euler("x", 12, degrees=True).as_matrix()
    m = pose_metrics(pred, gt)
    # camera 0 takes part in 4 of the 10 pairs: those have a 12 deg rotation error
    assert m["RRA@10"] == pytest.approx(0.6) and m["RRA@15"] == 1.0
    assert mean_average_accuracy(np.array([0.5, 12.5, 40.0])) == pytest.approx((30 + 18 + 0) / 90)
