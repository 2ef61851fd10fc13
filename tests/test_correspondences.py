"""Ground-truth token correspondences (geometry.patch_correspondences) and the cross-attention
supervision built on them (train.losses.attention_match_loss)."""

from __future__ import annotations

import math

import pytest
import torch

from mono3r.geometry import depth_to_points, patch_correspondences, transform_points
from mono3r.train.losses import attention_match_loss

P = 16


def _plane_view(h=64, w=96, z=2.0, f=100.0, shift_x=0.0):
    """A fronto-parallel plane at depth ``z`` seen by a camera at ``x = shift_x`` (no rotation)."""
    K = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], dtype=torch.float64)
    pose = torch.eye(4, dtype=torch.float64)
    pose[0, 3] = shift_x
    depth = torch.full((h, w), z, dtype=torch.float64)
    world = transform_points(pose, depth_to_points(depth, K))
    return dict(K=K[None], pose=pose[None], depth=depth[None], pts=world[None], valid=torch.ones(1, h, w, dtype=bool))


def _match(a, b, **kw):
    return patch_correspondences(
        a["pts"], a["valid"], torch.linalg.inv(b["pose"]), b["K"], b["depth"], b["valid"], P, **kw
    )


def test_a_view_matches_itself_token_for_token():
    v = _plane_view()
    target, matched = _match(v, v)
    assert matched.all()
    assert torch.equal(target[0], torch.arange(4 * 6))


def test_a_sideways_camera_shifts_matches_by_whole_tokens_and_drops_what_leaves_the_image():
    a = _plane_view()
    # The second camera moves right by one token's width on the plane: points move one token left.
    b = _plane_view(shift_x=P * 2.0 / 100.0)
    target, matched = _match(a, b)
    t, m = target[0].view(4, 6), matched[0].view(4, 6)
    assert not m[:, 0].any()  # the first column leaves the other image
    assert m[:, 1:].all()
    rows = torch.arange(4)[:, None]
    assert torch.equal(t[:, 1:], rows * 6 + torch.arange(5)[None])
    assert (target[~matched] == -1).all()


def test_occluded_and_invalid_points_are_not_matched():
    a, b = _plane_view(), _plane_view()
    b["depth"] = b["depth"].clone()
    b["depth"][0, :P, :P] = 1.0  # something in front of the plane in b's first token
    b["valid"] = b["valid"].clone()
    b["valid"][0, P : 2 * P, :P] = False  # and b's token (1, 0) is sky
    a["valid"] = a["valid"].clone()
    a["valid"][0, P // 2, 5 * P + P // 2] = False  # a's token (0, 5) has no point at its centre
    target, matched = _match(a, b)
    m = matched[0].view(4, 6)
    assert not m[0, 0] and not m[1, 0] and not m[0, 5]
    assert int(m.sum()) == 24 - 3
    # a looser depth tolerance accepts the occluder as "the same surface"
    _, loose = _match(a, b, depth_tolerance=1.5)
    assert bool(loose[0, 0])


def test_points_behind_the_other_camera_are_not_matched():
    a = _plane_view()
    b = _plane_view()
    b["pose"] = b["pose"].clone()
    b["pose"][0, 2, 3] = 5.0  # b stands beyond the plane, looking away from it
    _, matched = _match(a, b)
    assert not matched.any()


def test_sizes_that_are_not_token_multiples_are_refused():
    v = _plane_view(h=60)
    with pytest.raises(ValueError, match="multiples of the patch size 16"):
        _match(v, v)


def test_attention_match_loss_rewards_attention_on_the_target():
    b, heads, n = 2, 3, 10
    target = torch.stack([torch.randperm(n, generator=torch.Generator().manual_seed(s)) for s in range(b)])
    matched = torch.ones(b, n, dtype=bool)
    uniform = torch.zeros(b, heads, n, n)
    loss, acc = attention_match_loss(uniform, target, matched)
    assert loss.item() == pytest.approx(math.log(n), rel=1e-6)
    peaked = torch.full((b, heads, n, n), -30.0).scatter(-1, target[:, None, :, None].expand(b, heads, n, 1), 30.0)
    loss, acc = attention_match_loss(peaked, target, matched)
    assert loss.item() < 1e-6 and acc.item() == 1.0
    # one head on target, the others uniform: -log(1/3 + 2/3 * 1/n), between the two
    one = uniform.clone()
    one[:, 0] = peaked[:, 0]
    loss, _ = attention_match_loss(one, target, matched)
    assert loss.item() == pytest.approx(-math.log(1 / 3 + 2 / 3 / n), rel=1e-4)
    # unmatched queries do not count, whatever their attention
    matched[:, 0] = False
    wrong = peaked.clone()
    wrong[:, :, 0] = peaked[:, :, 1]
    assert attention_match_loss(wrong, target, matched)[0].item() < 1e-6
    assert attention_match_loss(wrong, target, torch.ones_like(matched))[0].item() > 1.0
    assert attention_match_loss(wrong, target, torch.zeros_like(matched))[0].item() == 0.0


def test_cross_attention_logits_are_the_scores_forward_uses():
    from mono3r.models.layers.attention import CrossAttention, _heads
    from mono3r.models.layers.rope import grid_positions, rope_table

    torch.manual_seed(0)
    attn = CrossAttention(24, 3)
    x, y = torch.randn(2, 6, 24), torch.randn(2, 8, 24)
    rx, ry = (rope_table(grid_positions(2, h, w), 8) for h, w in ((2, 3), (2, 4)))
    logits = attn.logits(x, y, rx, ry)
    assert logits.shape == (2, 3, 6, 8)
    v = _heads(attn.projv(y), 3)
    by_hand = attn.proj((logits.softmax(-1) @ v).transpose(1, 2).reshape(2, 6, 24))
    torch.testing.assert_close(by_hand, attn(x, y, rx, ry), rtol=1e-5, atol=1e-6)


def test_cross_attention_scores_collects_every_block_and_removes_its_hooks():
    from conftest import tiny_checkpoints

    from mono3r.checkpoints import load_pairwise
    from mono3r.models.pairwise import cross_attention_scores

    net = load_pairwise(tiny_checkpoints()["pairwise"])
    img = torch.rand(2, 3, 32, 32) * 2 - 1
    with torch.no_grad(), cross_attention_scores(net) as scores:
        net(img, img.flip(-1))
    depth = len(net.dec_blocks)
    assert sorted((v, k) for v, k, _ in scores) == [(v, k) for v in (0, 1) for k in range(depth)]
    n = (32 // net.cfg.patch_size) ** 2
    assert all(lg.shape == (2, net.cfg.dec_num_heads, n, n) for _, _, lg in scores)
    assert not any(b.cross_attn._forward_hooks for b in (*net.dec_blocks, *net.dec_blocks2))
    with torch.no_grad():
        net(img, img)
    assert len(scores) == 2 * depth  # nothing is collected after the block
