"""Confidence-weighted Umeyama Sim(3) alignment, batched and differentiable.

``umeyama(x, y, w)`` returns ``(s, R, t)`` minimising ``sum_n w_n |s R x_n + t - y_n|^2`` with
``R`` a proper rotation (reflections are corrected, ``det R = +1``). The solve is
``roma.rigid_points_registration`` (its SVD backward is regularised for repeated singular
values, so planar and collinear sets give finite gradients). Degenerate inputs get a defined
result instead of NaN:
- total weight ``<= eps`` (e.g. all-zero weights): the identity ``s = 1, R = I, t = 0``;
- weighted spread of ``x`` ``<= eps`` (all weighted points coincide): ``s = 1, R = I``,
  ``t = mean_y - mean_x`` (a pure translation).
Collinear and planar sets are solved normally; the rotation about their degenerate axes is
whatever the SVD returns, and the fit itself is exact for noise-free data.
"""

from __future__ import annotations

from typing import NamedTuple

import roma
import torch

from .pointmaps import rotate


class Sim3(NamedTuple):
    """``y = s * R @ x + t``; ``s (B,)``, ``R (B, 3, 3)``, ``t (B, 3)``."""

    s: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        """Transform points ``(B, ..., 3)`` (or ``(..., 3)`` for an unbatched Sim3)."""
        if self.s.dim() == 0:
            return (self.s * x.reshape(-1, 3) @ self.R.T + self.t).reshape(x.shape)
        b = x.shape[0]
        flat = x.reshape(b, -1, 3)
        out = self.s[:, None, None] * rotate(flat, self.R) + self.t[:, None]
        return out.reshape(x.shape)

    def inverse_apply(self, y: torch.Tensor) -> torch.Tensor:
        """The inverse map ``x = R^T (y - t) / s`` on ``(B, ..., 3)``."""
        b = y.shape[0]
        flat = rotate(y.reshape(b, -1, 3) - self.t[:, None], self.R.transpose(1, 2))
        return (flat / self.s[:, None, None]).reshape(y.shape)


def umeyama(
    x: torch.Tensor,
    y: torch.Tensor,
    weights: torch.Tensor | None = None,
    with_scale: bool = True,
    eps: float = 1e-12,
) -> Sim3:
    """Fit ``y ~ s R x + t`` for ``x, y (B, N, 3)`` (or ``(N, 3)``) and weights ``(B, N)`` >= 0."""
    single = x.dim() == 2
    if single:
        x, y = x[None], y[None]
        weights = None if weights is None else weights[None]
    b, n, _ = x.shape
    w = torch.ones(b, n, dtype=x.dtype, device=x.device) if weights is None else weights.to(x.dtype).clamp_min(0)
    wsum = w.sum(1)
    no_weight = wsum <= eps
    wn = w / wsum.clamp_min(eps)[:, None]
    mx = (wn[..., None] * x).sum(1)
    my = (wn[..., None] * y).sum(1)
    spread = (wn * (x - mx[:, None]).square().sum(-1)).sum(1)
    degenerate = no_weight | (spread <= eps)
    # Feed roma a well-posed problem on degenerate rows, then overwrite them.
    if bool(degenerate.any()):
        w = torch.where(degenerate[:, None], torch.ones_like(w), w)
        g = torch.Generator(device=x.device).manual_seed(0)
        x = torch.where(degenerate[:, None, None], torch.randn(x.shape, generator=g, dtype=x.dtype, device=x.device), x)
    out = roma.rigid_points_registration(x, y, weights=w, compute_scaling=with_scale)
    R, t = out[0], out[1]
    s = out[2] if with_scale else torch.ones(b, dtype=x.dtype, device=x.device)
    eye = torch.eye(3, dtype=x.dtype, device=x.device).expand(b, 3, 3)
    R = torch.where(degenerate[:, None, None], eye, R)
    s = torch.where(degenerate, torch.ones_like(s), s)
    t = torch.where(no_weight[:, None], torch.zeros_like(t), torch.where(degenerate[:, None], my - mx, t))
    res = Sim3(s, R, t)
    return Sim3(s[0], R[0], t[0]) if single else res
