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
