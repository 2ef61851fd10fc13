"""The paper's training objective (§3.4): ``L = L_pair + L_refine``.

Both compare scale-normalised pointmaps: predicted points of the two views are divided by
``z``, their mean distance to the origin of view 1's frame over valid pixels (per pair), and
ground-truth points (also in view 1's frame) by their own ``z̄`` (DUSt3R's ``avg_dis``).
- ``L_pair``: DUSt3R's confidence-aware regression ``w * |P/z - P̄/z̄| - α log w``, averaged over
  each view's valid pixels and summed over the two views.
- ``L_refine``: ``sum_{v=1..N} γ^{N-v} sum_i mean |P^v_i / z_v - P̄_i / z̄|`` (each iterate
  normalised by its own ``z_v``), ``γ = 0.9``.
Shapes: points ``(B, H, W, 3)``, conf and valid masks ``(B, H, W)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


def normalize_pair(p1: torch.Tensor, p2: torch.Tensor, v1: torch.Tensor, v2: torch.Tensor):
    """Divide both views by the per-pair mean norm of their valid points."""
    d = torch.cat([(p1.norm(dim=-1) * v1).flatten(1), (p2.norm(dim=-1) * v2).flatten(1)], dim=1).sum(1)
    n = torch.cat([v1.flatten(1), v2.flatten(1)], dim=1).sum(1)
    z = (d / (n + 1e-8)).clamp_min(1e-8)[:, None, None, None]
    return p1 / z, p2 / z


def _regression(pred1, pred2, gt1, gt2, v1, v2):
    """Per-pixel ``|P/z - P̄/z̄|`` for both views (masked pixels are computed but ignored later)."""
    f1, f2 = v1.to(pred1.dtype), v2.to(pred1.dtype)
    a1, a2 = normalize_pair(pred1, pred2, f1, f2)
    b1, b2 = normalize_pair(gt1, gt2, f1, f2)
    return (a1 - b1).norm(dim=-1), (a2 - b2).norm(dim=-1)


def _masked_mean(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    return (x * valid).sum() / valid.sum().clamp_min(1)


def pair_loss(pred1, pred2, conf1, conf2, gt1, gt2, valid1, valid2, alpha: float = 0.2) -> torch.Tensor:
    """``L_pair`` (DUSt3R's ConfLoss over Regr3D with ``avg_dis`` normalisation)."""
    l1, l2 = _regression(pred1, pred2, gt1, gt2, valid1, valid2)
    f1, f2 = valid1.to(l1.dtype), valid2.to(l1.dtype)
    c1 = l1 * conf1 - alpha * torch.log(conf1)
    c2 = l2 * conf2 - alpha * torch.log(conf2)
    return _masked_mean(c1, f1) + _masked_mean(c2, f2)


def refine_loss(iterates, gt1, gt2, valid1, valid2, gamma: float = 0.9) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """``L_refine`` over ``iterates = [(P^1_1, P^1_2), ..., (P^N_1, P^N_2)]``; returns the total
    and the unweighted per-iteration terms."""
    n = len(iterates)
    terms = []
    f1, f2 = valid1.to(gt1.dtype), valid2.to(gt1.dtype)
    for p1, p2 in iterates:
        l1, l2 = _regression(p1, p2, gt1, gt2, valid1, valid2)
        terms.append(_masked_mean(l1, f1) + _masked_mean(l2, f2))
    total = sum(gamma ** (n - 1 - v) * t for v, t in enumerate(terms)) if terms else gt1.new_zeros(())
    return total, terms


@dataclass
class LossOutput:
    total: torch.Tensor
    pair: torch.Tensor
    refine: torch.Tensor
    per_iteration: list[torch.Tensor]


def mono3r_loss(out, gt1, gt2, valid1, valid2, alpha: float = 0.2, gamma: float = 0.9) -> LossOutput:
    """Total objective for a :class:`~mono3r.models.Mono3ROutput` (``iterates[0]`` is ``P^0``)."""
    p1, p2 = out.iterates[0]
    lp = pair_loss(p1, p2, out.conf1, out.conf2, gt1, gt2, valid1, valid2, alpha)
    lr, terms = refine_loss(out.iterates[1:], gt1, gt2, valid1, valid2, gamma)
    return LossOutput(lp + lr, lp, lr, terms)


# ---------------------------------------------------------------------- monocular (MoGe) objective
def _solve_scale_zshift(pred: torch.Tensor, gt: torch.Tensor, w: torch.Tensor):
    """Weighted least squares for ``s, t`` in ``s p + t e_z ≈ q`` (x, y constrain ``s`` only)."""
    sw = w.sum(1).clamp_min(1e-12)
    pz, qz = pred[..., 2], gt[..., 2]
    a11 = (w * (pred * pred).sum(-1)).sum(1)
    a12 = (w * pz).sum(1)
    b1 = (w * (pred * gt).sum(-1)).sum(1)
    b2 = (w * qz).sum(1)
    det = (a11 * sw - a12 * a12).clamp_min(1e-18)
    return (b1 * sw - a12 * b2) / det, (a11 * b2 - a12 * b1) / det


def fit_scale_zshift(
    pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, rounds: int = 3, keep: float = 0.9
) -> tuple[torch.Tensor, torch.Tensor]:
    """Scale ``s (B,)`` and z-shift ``t (B,)`` minimising ``sum |s p + t e_z - q|² / z_q``, fitted on
    the ``keep`` fraction of valid pixels nearest the current fit, ``rounds`` times from a
    median start (a truncated, outlier-robust fit in the spirit of MoGe's ROE solver); the scale
    is kept positive (a mirrored fit is refused).

    ``pred, gt (B, N, 3)`` camera-frame points, ``valid (B, N)`` bool. Which pixels are kept is
    decided without gradient; the final solve is differentiable in ``pred``, so ``s p + t e_z``
    does not change when ``pred`` is scaled or z-shifted and a loss on it gives the network no
    push along those free directions. (With ``s, t`` held constant instead, an L1 loss drifts
    the prediction's scale without bound: measured, mean log z at -4.6 by step 100.)
    """
    pred, gt = pred.double(), gt.double()
    inv_z = 1 / gt[..., 2].clamp_min(1e-6)
    with torch.no_grad():
        p = pred.detach()
        # Robust start: x, y carry the scale alone (median ratio), z then gives the shift (median).
        nan = torch.full_like(inv_z, float("nan"))
        ratio = (p[..., :2] * gt[..., :2]).sum(-1) / (p[..., :2] * p[..., :2]).sum(-1).clamp_min(1e-12)
        s = s0 = torch.where(valid, ratio, nan).nanmedian(1).values.nan_to_num(1.0)
        t = torch.where(valid, gt[..., 2] - s[:, None] * p[..., 2], nan).nanmedian(1).values.nan_to_num(0.0)
        for r in range(rounds):
            # Keep the `keep` fraction of valid pixels nearest the current fit, then refit.
            shift = torch.stack([torch.zeros_like(t), torch.zeros_like(t), t], -1)[:, None]
            res = (s[:, None, None] * p + shift - gt).norm(dim=-1) * inv_z
            res = torch.where(valid, res, torch.full_like(res, float("inf")))
            n_keep = (valid.sum(1).double() * keep).clamp_min(1).long()
            thresh = torch.sort(res, dim=1).values.gather(1, (n_keep - 1)[:, None])
            w = torch.where(res <= thresh, valid.double() * inv_z, torch.zeros_like(inv_z))
            if r < rounds - 1:
                s, t = _solve_scale_zshift(p, gt, w)
    s, t = _solve_scale_zshift(pred, gt, w)
    # A scale <= 0 mirrors the prediction; in training from scratch that is a trap (measured:
    # x learnt mirrored, z inverted, stuck at a relative error of 1.1). Keep the orientation:
    # a non-positive fit falls back to the robust start's |scale|, the shift refitted for it.
    bad = s.detach() <= 0
    if bad.any():
        s_pos = torch.where(bad, s0.abs().clamp_min(1e-6), s)
        t_pos = (w * (gt[..., 2] - s_pos[:, None] * pred[..., 2])).sum(1) / w.sum(1).clamp_min(1e-12)
        s, t = s_pos, torch.where(bad, t_pos, t)
    return s.float(), t.float()


def _grid_patches(x: torch.Tensor, g: int) -> torch.Tensor:
    """``(B, H, W, C)`` -> ``(B g g, H W / g^2, C)``: the pixels of each cell of a ``g x g`` grid."""
    b, h, w, c = x.shape
    return x.reshape(b, g, h // g, g, w // g, c).permute(0, 1, 3, 2, 4, 5).reshape(b * g * g, -1, c)


def local_points_loss(
    points: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, grids: tuple[int, ...] = (4, 8), min_valid: int = 16
) -> torch.Tensor:
    """Multi-scale local geometry loss: each image cut into a ``g x g`` grid of patches per ``g`` in
    ``grids``; in each patch the prediction gets its own scale ``s > 0`` and 3D shift ``t``
    (weighted least squares, weights ``1 / z_q``, differentiable as in :func:`fit_scale_zshift`)
    and pays ``mean |s p + t - q|_1 / z_q``. The mean over patches with at least ``min_valid``
    valid pixels, averaged over the grids; 0 when no patch has that many.

    ``points, gt (B, H, W, 3)`` camera-frame points, ``valid (B, H, W)`` bool; ``H`` and ``W``
    divisible by every ``g``. MoGe-v1 draws its local regions as 3D balls around sampled pixels,
    their radius a fraction of the anchor's depth; image-grid patches are our simpler stand-in:
    both ask that a region's shape be right up to its own scale and shift, which the global
    fit alone cannot see in a small region beside a large one.
    """
    b, h, w, _ = points.shape
    per_grid = []
    for g in grids:
        if h % g or w % g:
            raise ValueError(f"grid {g}: the {h} x {w} image does not divide into {g} x {g} patches")
        p, q = _grid_patches(points.double(), g), _grid_patches(gt.double(), g)
        v = _grid_patches(valid[..., None], g).squeeze(-1)
        inv_z = 1 / q[..., 2].clamp_min(1e-6)
        wt = v.double() * inv_z
        sw = wt.sum(1, keepdim=True).clamp_min(1e-12)
        p_mean = (wt[..., None] * p).sum(1, keepdim=True) / sw[..., None]
        q_mean = (wt[..., None] * q).sum(1, keepdim=True) / sw[..., None]
        dp, dq = p - p_mean, q - q_mean
        scale = (wt * (dp * dq).sum(-1)).sum(1) / (wt * (dp * dp).sum(-1)).sum(1).clamp_min(1e-18)
        scale = scale.clamp_min(1e-6)[:, None, None]  # a mirrored fit is refused, as globally
        err = (scale * dp + q_mean - q).abs().sum(-1) * inv_z
        n = v.sum(1)
        use = n >= min_valid
        if use.any():
            per_patch = (err * v).sum(1)[use] / n[use]
            per_grid.append(per_patch.mean())
    if not per_grid:
        return points.sum() * 0.0
    return torch.stack(per_grid).mean().float()


@dataclass
class MonoLossOutput:
    total: torch.Tensor
    points: torch.Tensor
    mask: torch.Tensor
    local: torch.Tensor | None = None


def moge_loss(
    points: torch.Tensor,
    mask: torch.Tensor,
    gt: torch.Tensor,
    valid: torch.Tensor,
    mask_weight: float = 1.0,
    anchor_weight: float = 0.1,
    local_weight: float = 0.0,
) -> MonoLossOutput:
    """MoGe-v1's objective on affine-invariant points.

    ``points (B, H, W, 3)`` predicted, ``mask (B, H, W)`` the raw mask output (valid where
    > 0.5), ``gt (B, H, W, 3)`` camera-frame ground truth, ``valid (B, H, W)`` bool (False on
    sky). Points: ``mean |s p + t e_z - q|_1 / z_q`` over valid pixels after the robust
    scale/z-shift fit of :func:`fit_scale_zshift`. Mask: squared error of the raw mask against
    ``valid`` (1 valid, 0 sky), over all pixels. Plus ``anchor_weight * (mean log z)^2``, a
    gauge term that keeps the scale-free prediction's scale near 1. With ``local_weight > 0``,
    plus that times :func:`local_points_loss` (MoGe's multi-scale local term; off by default,
    which every shipped branch was trained with).
    """
    b = points.shape[0]
    p, q, v = points.reshape(b, -1, 3).float(), gt.reshape(b, -1, 3).float(), valid.reshape(b, -1)
    s, t = fit_scale_zshift(p, q, v)
    aligned = s[:, None, None] * p + torch.stack([torch.zeros_like(t), torch.zeros_like(t), t], -1)[:, None]
    err = (aligned - q).abs().sum(-1) / q[..., 2].clamp_min(1e-6)
    lp = _masked_mean(err, v.to(err.dtype))
    lm = (mask.float() - valid.float()).square().mean()
    # The points term ignores the prediction's global scale, so with the exp remap its log-scale
    # drifts freely (measured: to z ~ 1e-44 within 70 steps, where the fit and all gradients
    # vanish). This term fixes that gauge at mean log z = 0 and leaves the shape alone.
    log_z = torch.log(p[..., 2].clamp_min(1e-12))
    anchor = (_masked_mean(log_z, v.to(log_z.dtype)) ** 2) * anchor_weight
    total = lp + mask_weight * lm + anchor
    local = None
    if local_weight > 0:
        local = local_points_loss(points, gt, valid)
        total = total + local_weight * local
    return MonoLossOutput(total, lp, lm, local)


# ---------------------------------------------------------------------- cross-view attention supervision
def attention_match_loss(
    logits: torch.Tensor, target: torch.Tensor, matched: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cross-entropy of where cross-attention looks against the ground-truth corresponding token.

    ``logits (B, heads, N_q, N_k)`` a decoder block's cross-attention scores (view ``a``'s
    queries, view ``b``'s keys), ``target (B, N_q)`` the token of view ``b`` that each query's
    token sees, ``matched (B, N_q)`` bool where it has one (see
    :func:`~mono3r.geometry.patch_correspondences`). The loss is ``-log`` of the attention
    weight on the target, averaged over heads first: one head looking at the right token is
    enough, the others stay free. Returns the mean over matched queries and the fraction of them
    whose head-averaged attention peaks on the target (no gradient).
    """
    p = logits.float().softmax(-1).mean(1)  # (B, N_q, N_k)
    idx = target.clamp_min(0)[..., None]
    nll = -p.gather(-1, idx)[..., 0].clamp_min(1e-8).log()
    m = matched.to(nll.dtype)
    loss = (nll * m).sum() / m.sum().clamp_min(1)
    with torch.no_grad():
        acc = ((p.argmax(-1) == target) & matched).sum() / matched.sum().clamp_min(1)
    return loss, acc


# ---------------------------------------------------------------------- cross-view completion (CroCo)
def completion_loss(pred: torch.Tensor, target: torch.Tensor, masks: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """CroCo's pretraining loss: mean squared error on the hidden patches only.

    ``pred, target (B, N, D)`` per-patch pixels (:func:`~mono3r.models.croco.patchify` of the
    image), ``masks (B, N)`` True where hidden. Each target patch is first normalised by its own
    mean and standard deviation (CroCo's ``norm_pix_loss``), so flat and textured patches weigh
    alike and the loss does not depend on the image's normalisation.
    """
    t = target.float()
    t = (t - t.mean(-1, keepdim=True)) / (t.var(-1, keepdim=True) + eps).sqrt()
    err = (pred.float() - t).square().mean(-1)
    m = masks.to(err.dtype)
    return (err * m).sum() / m.sum().clamp_min(1)
