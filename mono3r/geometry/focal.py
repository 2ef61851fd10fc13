"""Recover focal length and z-shift from an affine-invariant pointmap (MoGe's ``infer``).

The pointmap is right up to scale and a shift ``s`` along z. Assuming a centred principal
point and square pixels, the optimal ``(f, s)`` minimise ``sum |f * xy / (z + s) - uv|^2`` over
valid pixels, with ``uv`` the view-plane grid (focal relative to half the image diagonal).
``f`` has a closed form for each ``s``; ``s`` is found by damped Gauss-Newton on the
eliminated (variable-projection) problem, batched and in float64, to the exact optimum
(upstream stops SciPy's LM early, within ~2e-5 of it).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .camera import normalized_view_plane_uv


def _nearest(x: torch.Tensor, size) -> torch.Tensor:
    return F.interpolate(x, size, mode="nearest")


def recover_focal_shift(
    points: torch.Tensor,
    mask: torch.Tensor | None = None,
    focal: torch.Tensor | None = None,
    downsample: tuple[int, int] = (64, 64),
    iters: int = 50,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``points (B, H, W, 3)``, ``mask (B, H, W)`` bool, optional known ``focal (B,)``.

    Returns ``(focal (B,), shift (B,))`` in ``points.dtype``; items with fewer than 2 valid
    samples get ``f = 1, s = 0``.
    """
    b, h, w, _ = points.shape
    uv = normalized_view_plane_uv(w, h, dtype=points.dtype, device=points.device)
    p = _nearest(points.permute(0, 3, 1, 2), downsample).permute(0, 2, 3, 1).reshape(b, -1, 3).double()
    uv = _nearest(uv.permute(2, 0, 1)[None], downsample)[0].permute(1, 2, 0).reshape(1, -1, 2).double()
    if mask is None:
        valid = torch.ones(p.shape[:2], dtype=torch.bool, device=p.device)
    else:
        valid = _nearest(mask.float()[:, None], downsample)[:, 0].reshape(b, -1) > 0
    wgt = valid.double()
    xy, z = p[..., :2], p[..., 2]
    fixed = focal is not None
    f_known = focal.double().reshape(b, 1) if fixed else None

    def residual(s):
        denom = z + s[:, None]
        proj = xy / denom[..., None]
        dproj = -proj / denom[..., None]
        if fixed:
            f, df = f_known, torch.zeros_like(f_known)
        else:
            a = (wgt[..., None] * proj * uv).sum((1, 2))
            c = (wgt[..., None] * proj.square()).sum((1, 2)).clamp_min(1e-300)
            da = (wgt[..., None] * dproj * uv).sum((1, 2))
            dc = 2 * (wgt[..., None] * proj * dproj).sum((1, 2))
            f = (a / c)[:, None]
            df = ((da * c - a * dc) / c.square())[:, None]
        r = (f[..., None] * proj - uv) * wgt[..., None]
        jac = (df[..., None] * proj + f[..., None] * dproj) * wgt[..., None]
        return r, jac, f[:, 0]

    s = torch.zeros(b, dtype=torch.float64, device=p.device)
    lam = torch.full_like(s, 1e-3)
    r, jac, _ = residual(s)
    cost = r.square().sum((1, 2))
    for _ in range(iters):
        g = (jac * r).sum((1, 2))
        hess = jac.square().sum((1, 2))
        step = -g / (hess * (1 + lam) + 1e-300)
        r_new, jac_new, _ = residual(s + step)
        cost_new = r_new.square().sum((1, 2))
        better = torch.isfinite(cost_new) & (cost_new <= cost)
        s = torch.where(better, s + step, s)
        lam = torch.where(better, lam * 0.3, lam * 10)
        r = torch.where(better[:, None, None], r_new, r)
        jac = torch.where(better[:, None, None], jac_new, jac)
        cost = torch.where(better, cost_new, cost)
    _, _, f = residual(s)
    few = valid.sum(1) < 2
    f = torch.where(few, torch.ones_like(f), f)
    s = torch.where(few, torch.zeros_like(s), s)
    if fixed:
        f = focal.double().reshape(b)
    return f.to(points.dtype), s.to(points.dtype)
