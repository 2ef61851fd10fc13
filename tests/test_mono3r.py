"""Refinement module, the Mono3R pair model and the training losses."""

from __future__ import annotations

import pytest
import torch
from conftest import parity_file, tiny_checkpoints

from mono3r.checkpoints import load_pairwise
from mono3r.geometry import umeyama
from mono3r.models import Mono3R, Refiner, RefinerConfig
from mono3r.models.pairwise import PairwiseConfig
from mono3r.train import mono3r_loss, pair_loss, refine_loss

LARGE = dict(enc_embed_dim=1024, enc_depth=24, enc_num_heads=16, dec_embed_dim=768, dec_depth=12, dec_num_heads=12)


@pytest.fixture(scope="module")
def model():
    return Mono3R.from_checkpoints(**tiny_checkpoints()).eval()


def _images(seed=0, b=1, h=64, w=64):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, h, w, generator=g) * 2 - 1, torch.rand(b, 3, h, w, generator=g) * 2 - 1


def _perturb(refiner, seed=0):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in refiner.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))


def test_fresh_refiner_is_identity_and_p0_is_dust3r(model):
    x1, x2 = _images()
    net = load_pairwise(parity_file("dust3r", "models", "tiny_dpt.pth"))
    with torch.no_grad():
        out, ref = model(x1, x2), net(x1, x2)
    assert torch.equal(out.iterates[0][0], ref.pts1) and torch.equal(out.iterates[0][1], ref.pts2)
    assert torch.equal(out.pts1, ref.pts1) and torch.equal(out.pts2, ref.pts2)
    assert len(out.iterates) == 3  # P^0, P^1, P^2 (N = 2 by default)
    assert out.mono1.shape == (1, 64, 64, 3) and out.mask1.dtype == torch.bool


def test_refiner_is_scale_equivariant():
    torch.manual_seed(0)
    ref = Refiner(RefinerConfig(pair_dim=16, mono_dim=64, cond_dim=16, point_dim=8, head_dim=16))
    _perturb(ref)
    b, h, w = 2, 32, 32
    pts = torch.randn(b, h, w, 3, dtype=torch.float64) + torch.tensor([0, 0, 4.0], dtype=torch.float64)
    mono = pts + 0.1 * torch.randn_like(pts)
    args = dict(
        mono_feat=torch.randn(b, 64, h, w, dtype=torch.float64),
        pair_feat=torch.randn(b, 16, h, w, dtype=torch.float64),
        conf=1 + torch.rand(b, h, w, dtype=torch.float64),
        image=torch.rand(b, 3, h, w, dtype=torch.float64) * 2 - 1,
        is_ref_view=torch.tensor([True, False]),
    )
    ref = ref.double()
    scale = Refiner.pair_scale(pts, pts)
    out1 = ref(pts, mono, scale=scale, **args)
    k = 37.5
    out2 = ref(pts * k, mono * k, scale=Refiner.pair_scale(pts * k, pts * k), **args)
    assert (out1[-1] - pts).abs().max() > 1e-3  # the perturbed refiner really changes the points
    torch.testing.assert_close(out2[-1], out1[-1] * k, rtol=1e-10, atol=1e-10)


def _refiner_inputs(b=2, h=32, w=32, seed=1):
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(b, h, w, 3, generator=g) + torch.tensor([0, 0, 4.0])
    return dict(
        pts=pts,
        mono=pts + 0.1 * torch.randn(pts.shape, generator=g),
        mono_feat=torch.randn(b, 64, h, w, generator=g),
        pair_feat=torch.randn(b, 16, h, w, generator=g),
        conf=1 + torch.rand(b, h, w, generator=g),
        image=torch.rand(b, 3, h, w, generator=g) * 2 - 1,
        is_ref_view=torch.tensor([True, False]),
        scale=torch.full((b,), 4.0),
    )


def test_refiner_feature_chunks_and_bf16():
    torch.manual_seed(0)
    ref = Refiner(RefinerConfig(pair_dim=16, mono_dim=64, cond_dim=16, point_dim=8, head_dim=16))
    x = _refiner_inputs()
    fresh = ref(**x)[-1]
    assert torch.equal(fresh, x["pts"])  # identity at init
    _perturb(ref)
    with torch.no_grad():
        whole = ref(**x)
        split = ref(**{**x, "mono_feat": x["mono_feat"].split(1), "pair_feat": x["pair_feat"].split(1)})
        for a, b in zip(whole, split):
            torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)  # per-view chunks: same values
        half = ref.half_precision_(torch.bfloat16)(**x)
    assert ref.dtype == torch.bfloat16 and half[-1].dtype == torch.float32
    delta, delta_half = whole[-1] - x["pts"], half[-1] - x["pts"]
    assert delta.abs().max() > 1e-2  # the perturbed refiner does move the points
    assert ((delta_half - delta).norm() / delta.norm()) < 2e-2  # bf16 convs: the update to ~1 %


def test_refiner_bf16_at_full_size_widths():
    """The released widths (F_i 128, F̂_i 64 channels) in bf16 against float32."""
    torch.manual_seed(0)
    ref = Refiner(RefinerConfig())
    x = _refiner_inputs(h=64, w=64)
    x["mono_feat"] = torch.randn(2, 64, 64, 64)
    x["pair_feat"] = torch.randn(2, 128, 64, 64)
    _perturb(ref)
    with torch.no_grad():
        delta = ref(**x)[-1] - x["pts"]
        delta_half = ref.half_precision_(torch.bfloat16)(**x)[-1] - x["pts"]
    assert ((delta_half - delta).norm() / delta.norm()) < 3e-2


def test_mono3r_scale_equivariance_end_to_end(model):
    """Scaling P^0 (and therefore M_i) by k scales every refined iterate by k."""
    _perturb(model.refiner, seed=3)
    try:
        x1, x2 = _images(1)
        with torch.no_grad():
            cache = model.encode_images(torch.cat([x1, x2]))
            out = model.forward_pair(cache[:1], cache[1:])
            assert (out.pts1 - out.iterates[0][0]).abs().max() > 1e-4
            # Scale the pairwise outputs by k through the depth head: emulate with a wrapper.
            k = 5.0
            orig = model.pairwise.decode

            def scaled(e1, e2, **kwargs):
                o = orig(e1, e2, **kwargs)
                o.pts1, o.pts2 = o.pts1 * k, o.pts2 * k
                return o

            model.pairwise.decode = scaled
            out_k = model.forward_pair(cache[:1], cache[1:])
        for a, b in ((out_k.pts1, out.pts1 * k), (out_k.pts2, out.pts2 * k), (out_k.mono2, out.mono2 * k)):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5 * b.abs().max().item())
    finally:
        model.pairwise.__dict__.pop("decode", None)
        torch.nn.init.zeros_(model.refiner.delta_head[-1].weight)
        torch.nn.init.zeros_(model.refiner.delta_head[-1].bias)


def test_alignment_of_exact_synthetic_pair():
    """Mono points that are an exact Sim(3) of the pairwise points align back to 1e-5."""
    g = torch.Generator().manual_seed(2)
    h, w = 24, 32
    depth = 2 + torch.rand(1, h, w, generator=g)
    ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    pts = torch.stack([(xs - w / 2) / 30 * depth[0], (ys - h / 2) / 30 * depth[0], depth[0]], dim=-1)[None]
    import roma

    R = roma.random_rotmat(1)[0]
    mono = (0.3 * pts.reshape(-1, 3) @ R.T + torch.tensor([0.1, -0.2, 0.5])).reshape(1, h, w, 3)
    conf = 1 + torch.rand(1, h, w, generator=g)
    sim = umeyama(mono.reshape(1, -1, 3), pts.reshape(1, -1, 3), conf.reshape(1, -1))
    assert (sim.apply(mono) - pts).abs().max() < 1e-5


def test_refinement_flops_budget():
    """At 224, the refiner costs <= 25% of the full-size pairwise branch per pair."""
    from torch.utils.flop_counter import FlopCounterMode

    from mono3r.models import PairwiseNet

    with torch.device("meta"):
        net = PairwiseNet(PairwiseConfig(**LARGE, img_size=(512, 512), head_type="dpt"))
    x = torch.empty(1, 3, 224, 224, device="meta")
    with FlopCounterMode(display=False) as fc:
        net(x, x)
    pair_flops = fc.get_total_flops()
    ref = Refiner(RefinerConfig())
    refine_flops = 2 * ref.flops_per_view(224, 224)
    assert pair_flops > 3e11
    assert refine_flops <= 0.25 * pair_flops, (refine_flops, pair_flops)


def test_save_and_load_round_trip(model, tmp_path):
    path = model.save(tmp_path / "mono3r.safetensors")
    again = Mono3R.load(path)
    x1, x2 = _images(4)
    with torch.no_grad():
        a, b = model(x1, x2), again(x1, x2)
    assert torch.equal(a.pts1, b.pts1) and torch.equal(a.mono2, b.mono2)
    assert not list(tmp_path.glob(".*tmp"))


def test_training_freezes_what_the_paper_freezes(model):
    params = model.set_trainable()
    names = {n for n, p in model.named_parameters() if p.requires_grad}
    assert all(not p.requires_grad for p in model.monocular.parameters())
    assert any(n.startswith("refiner.") for n in names)
    n = len(model.pairwise.dec_blocks)
    for view in ("dec_blocks", "dec_blocks2"):  # exactly the last two blocks of each view (the paper's)
        trained = {k for k in range(n) if f"pairwise.{view}.{k}.mlp.fc1.weight" in names}
        assert trained == {n - 2, n - 1}, (view, trained)
    assert not any(n.startswith("pairwise.enc_blocks") for n in names)
    assert len(params) == len(names)
    model.train()
    assert not model.monocular.training
    model.eval().requires_grad_(False)


def _gt(b=2, h=8, w=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    gt1 = torch.randn(b, h, w, 3, generator=g, dtype=torch.float64) + torch.tensor([0, 0, 3.0], dtype=torch.float64)
    gt2 = torch.randn(b, h, w, 3, generator=g, dtype=torch.float64) + torch.tensor([0, 0, 3.0], dtype=torch.float64)
    v1 = torch.rand(b, h, w, generator=g) > 0.2
    v2 = torch.rand(b, h, w, generator=g) > 0.2
    return gt1, gt2, v1, v2


def test_losses_gradcheck():
    gt1, gt2, v1, v2 = _gt(b=1, h=3, w=3)
    p1 = (gt1 + 0.1).requires_grad_(True)
    p2 = (gt2 - 0.1).requires_grad_(True)
    c1 = (1 + torch.rand_like(gt1[..., 0])).requires_grad_(True)
    c2 = (1 + torch.rand_like(gt2[..., 0])).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b, c, d: pair_loss(a, b, c, d, gt1, gt2, v1, v2), (p1, p2, c1, c2))
    assert torch.autograd.gradcheck(lambda a, b: refine_loss([(a, b), (a * 1.1, b)], gt1, gt2, v1, v2)[0], (p1, p2))


def test_perfect_prediction_is_the_minimum():
    gt1, gt2, v1, v2 = _gt()
    conf = torch.full(gt1.shape[:-1], 2.0, dtype=torch.float64)
    # Any global scale of a perfect prediction is perfect (the loss normalises scale).
    perfect = [(gt1 * 3.0, gt2 * 3.0)] * 2
    total, terms = refine_loss(perfect, gt1, gt2, v1, v2)
    assert total.abs() < 1e-12 and all(t.abs() < 1e-12 for t in terms)
    base = pair_loss(gt1 * 3, gt2 * 3, conf, conf, gt1, gt2, v1, v2)
    for seed in range(5):
        g = torch.Generator().manual_seed(seed)
        noise = 0.01 * torch.randn(gt1.shape, generator=g, dtype=torch.float64)
        assert pair_loss(gt1 + noise, gt2, conf, conf, gt1, gt2, v1, v2) > base
        assert refine_loss([(gt1 + noise, gt2)], gt1, gt2, v1, v2)[0] > 0
    # Invalid pixels do not count, neither in the residual nor in the normaliser.
    far = gt1.clone()
    far[~v1] += 100
    assert refine_loss([(far, gt2)], gt1, gt2, v1, v2)[0].abs() < 1e-12
    torch.testing.assert_close(pair_loss(far, gt2, conf, conf, gt1, gt2, v1, v2), base)


def test_refine_loss_weights_later_iterations_more():
    gt1, gt2, v1, v2 = _gt()
    bad = (gt1 + 0.3, gt2)
    good = (gt1, gt2)
    late_bad, _ = refine_loss([good, bad], gt1, gt2, v1, v2)
    early_bad, _ = refine_loss([bad, good], gt1, gt2, v1, v2)
    assert late_bad > early_bad
    torch.testing.assert_close(early_bad / late_bad, torch.tensor(0.9, dtype=torch.float64))


def test_mono3r_loss_on_model_output(model):
    x1, x2 = _images(5)
    out = model(x1, x2)
    gt1, gt2 = out.pts1.detach() * 2, out.pts2.detach() * 2
    v = torch.ones(out.pts1.shape[:-1], dtype=torch.bool)
    loss = mono3r_loss(out, gt1, gt2, v, v)
    assert loss.refine.abs() < 1e-5  # identity refiner: iterates equal P^0 which equals gt up to scale
    assert torch.isfinite(loss.total)


def test_half_precision_trunks_keep_float32_outputs():
    """bf16 transformer weights (heads fp32): outputs stay float32 and close to the fp32 run."""
    x1, x2 = _images(6)
    net = load_pairwise(parity_file("dust3r", "models", "tiny_dpt.pth"))
    with torch.no_grad():
        ref = net(x1, x2)
        net.half_precision_(torch.bfloat16)
        out = net(x1, x2)
    assert net.enc_blocks[0].attn.qkv.weight.dtype == torch.bfloat16
    assert net.downstream_head1.dpt.head[4].weight.dtype == torch.float32
    # mixed precision: norms (and the residual stream) stay float32
    assert net.enc_blocks[0].norm1.weight.dtype == torch.float32 and net.dec_norm.weight.dtype == torch.float32
    assert net.encode(x1).tokens.dtype == torch.float32
    assert out.pts1.dtype == torch.float32 and out.feat1.dtype == torch.float32
    # 9.9e-3 measured; with the residual stream in bf16 too it was 1.7e-2
    assert (out.pts1 - ref.pts1).abs().max() / ref.pts1.abs().max() < 1.3e-2
    assert (out.conf2 - ref.conf2).abs().max() / ref.conf2.abs().max() < 1e-2
    m = Mono3R.from_checkpoints(**tiny_checkpoints()).eval()
    with torch.no_grad():
        a = m(x1, x2)
        m.half_precision_(torch.bfloat16)
        b = m(x1, x2)
    assert torch.isfinite(b.pts1).all() and b.mono1.dtype == torch.float32
    both = a.mask1 & b.mask1  # mask flips at the threshold zero a pixel in one run only
    assert (a.mask1 != b.mask1).float().mean() < 0.02
    assert (b.mono1 - a.mono1)[both].abs().max() / a.mono1[both].abs().max() < 5e-2


def _naive_refiner(ref: Refiner, pts, mono, mono_feat, pair_feat, conf, image, is_ref_view, scale):
    """The refinement as the module docstring states it, written plainly: concatenated inputs,
    the ConvGRU's convs on ``[h, x]`` and a separate context conv."""
    import torch.nn.functional as F

    s = ref.cfg.stride
    k = scale[:, None, None, None]
    chw = lambda t: t.permute(0, 3, 1, 2)  # noqa: E731
    flag = is_ref_view.to(pts.dtype)[:, None, None, None].expand(-1, 1, *pts.shape[1:3])
    static = torch.cat([chw(mono / k), mono_feat, pair_feat, conf.clamp_min(1e-6).log()[:, None], image, flag], 1)
    cond = ref.cond_encoder(static)
    cz, cr, ch = ref.context(cond).chunk(3, 1)
    h = torch.tanh(F.avg_pool2d(mono_feat, s))
    cur, out = pts, []
    for _ in range(ref.cfg.iters):
        p = cur / k
        x = torch.cat([cond, ref.point_encoder(chw(torch.cat([p, mono / k - p], -1)))], 1)
        hx = torch.cat([h, x], 1)
        z = torch.sigmoid(ref.gru.convz(hx) + cz)
        r = torch.sigmoid(ref.gru.convr(hx) + cr)
        h_tilde = torch.tanh(ref.gru.convh(torch.cat([r * h, x], 1)) + ch)
        h = (1 - z) * h + z * h_tilde
        cur = cur + F.pixel_shuffle(ref.delta_head(h), s).permute(0, 2, 3, 1) * k
        out.append(cur)
    return out


def test_refiner_equals_its_plain_definition():
    """Split first conv, per-view chunks, split gates and the folded context conv change the
    arithmetic, not the function."""
    torch.manual_seed(0)
    ref = Refiner(RefinerConfig(pair_dim=16, mono_dim=64, cond_dim=16, point_dim=8, head_dim=16)).double()
    _perturb(ref)
    x = {k: (v.double() if v.is_floating_point() else v) for k, v in _refiner_inputs().items()}
    with torch.no_grad():
        ours = ref(**{**x, "pair_feat": x["pair_feat"].split(1)})
        plain = _naive_refiner(ref, **x)
    for a, b in zip(ours, plain, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def test_anchor_to_takes_out_exactly_the_similarity():
    from mono3r.geometry.rotation import rotvec_to_matrix
    from mono3r.geometry.sim3 import Sim3
    from mono3r.models.refine import anchor_to

    g = torch.Generator().manual_seed(0)
    target = torch.randn(2, 8, 8, 3, generator=g, dtype=torch.float64) + torch.tensor([0, 0, 5.0], dtype=torch.float64)
    w = torch.rand(2, 64, generator=g, dtype=torch.float64)
    sim = Sim3(
        torch.tensor([1.7, 0.6], dtype=torch.float64),
        rotvec_to_matrix(torch.tensor([[0.1, -0.2, 0.3], [-0.6, 0.5, 0.7]], dtype=torch.float64)),
        torch.tensor([[1.0, -2, 3], [0, 0.5, -1]], dtype=torch.float64),
    )
    torch.testing.assert_close(anchor_to(sim.apply(target), target, w), target, rtol=0, atol=1e-6)
    # A change of shape survives; the pose and scale it came with do not: fitting the result
    # back to the target gives the identity.
    bumped = target + 0.3 * torch.randn(target.shape, generator=g, dtype=torch.float64)
    out = anchor_to(sim.apply(bumped), target, w)
    fit = umeyama(out.reshape(2, -1, 3), target.reshape(2, -1, 3), w)
    torch.testing.assert_close(fit.s, torch.ones(2, dtype=torch.float64), rtol=0, atol=1e-6)
    torch.testing.assert_close(fit.R, torch.eye(3, dtype=torch.float64).expand(2, 3, 3), rtol=0, atol=1e-6)
    torch.testing.assert_close(fit.t, torch.zeros(2, 3, dtype=torch.float64), rtol=0, atol=1e-6)
    assert (out - target).abs().max() > 0.1
    torch.testing.assert_close(out, anchor_to(bumped, target, w), rtol=0, atol=1e-6)


def test_sim3_anchor_keeps_each_view_in_place():
    """With ``anchor="sim3"`` every iterate keeps P^0's pose and scale (the weighted Umeyama fit of
    the iterate to P^0 is the identity) while still being reshaped; ``"none"`` moves the view."""
    torch.manual_seed(0)
    cfg = dict(pair_dim=16, mono_dim=64, cond_dim=16, point_dim=8, head_dim=16)
    free, anchored = Refiner(RefinerConfig(**cfg)), Refiner(RefinerConfig(**cfg, anchor="sim3"))
    x = _refiner_inputs()
    assert torch.equal(anchored(**x)[-1], x["pts"])  # identity at init: no fit, bit-exact
    _perturb(free)
    anchored.load_state_dict(free.state_dict())
    w = x["conf"] * (torch.rand(x["conf"].shape) > 0.3)  # some pixels without a monocular point
    with torch.no_grad():
        out_free = free(**x, anchor_weight=w)
        out = anchored(**x, anchor_weight=w)
    flat = lambda t: t.reshape(2, -1, 3)  # noqa: E731
    for it in out:
        fit = umeyama(flat(it), flat(x["pts"]), w.reshape(2, -1))
        torch.testing.assert_close(fit.s, torch.ones(2), rtol=0, atol=1e-4)
        torch.testing.assert_close(fit.R, torch.eye(3).expand(2, 3, 3), rtol=0, atol=1e-4)
        assert (it - x["pts"]).abs().max() > 1e-2  # still reshaped
    loose = umeyama(flat(out_free[-1]), flat(x["pts"]), w.reshape(2, -1))
    assert (loose.s - 1).abs().max() > 1e-3 or (loose.t.abs().max() > 1e-2)  # the free one moves the view
    # Gradients flow through the fit.
    anchored.zero_grad()
    anchored(**x, anchor_weight=w)[-1].square().mean().backward()
    assert anchored.delta_head[-1].weight.grad.abs().sum() > 0


def test_anchor_is_validated_and_stored(model, tmp_path):
    from mono3r.checkpoints import CheckpointError
    from mono3r.checkpoints.state_dict import read_ours, save_ours

    with pytest.raises(ValueError, match="anchor='rigid'"):
        RefinerConfig(anchor="rigid")
    model.refiner.cfg.anchor = "sim3"
    try:
        path = model.save(tmp_path / "anchored.safetensors")
    finally:
        model.refiner.cfg.anchor = "none"
    assert Mono3R.load(path).refiner.cfg.anchor == "sim3"
    kind, config, _ = read_ours(path)
    config["refiner"].pop("anchor")  # a file written before the option: the paper's refinement
    old = save_ours(tmp_path / "old.safetensors", model, kind, config)
    assert Mono3R.load(old).refiner.cfg.anchor == "none"
    config["refiner"]["anchor"] = "rigid"
    bad = save_ours(tmp_path / "bad.safetensors", model, kind, config)
    with pytest.raises(CheckpointError, match="anchor"):
        Mono3R.load(bad)
