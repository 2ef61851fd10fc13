"""Confidence-weighted Umeyama Sim(3) alignment, batched and differentiable.

``umeyama(x, y, w)`` returns ``(s, R, t)`` minimising ``sum_n w_n |s R x_n + t - y_n|^2`` with
``R`` a proper rotation (reflections are corrected, ``det R = +1``). It is split in
two steps, :func:`weighted_moments` and :func:`sim3_from_moments`, so that callers holding
the moments in another form (global alignment sums them with matrix products) share the
solve. Where gradients flow, the rotation is ``roma.special_procrustes`` (its SVD backward is
regularised for repeated singular values, so planar and collinear sets give finite gradients);
elsewhere the same SVD solution, :func:`~mono3r.geometry.rotation.nearest_rotation`. Degenerate
inputs get a defined result instead of NaN:
- total weight ``<= eps`` (e.g. all-zero weights): the identity ``s = 1, R = I, t = 0``;
- weighted spread of ``x`` ``<= eps`` (all weighted points coincide): ``s = 1, R = I``,
  ``t = mean_y - mean_x`` (a pure translation).
Collinear and planar sets are solved normally; the rotation about their degenerate axes is
whatever the SVD returns, and the fit itself is exact for noise-free data.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .pointmaps import rotate
from .rotation import nearest_rotation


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


class Moments(NamedTuple):
    """Weighted first and second moments of a correspondence set ``x -> y`` (weights normalised).

    ``wsum (B,)`` total weight; ``mean_x, mean_y (B, 3)``; ``cov (B, 3, 3)`` is
    ``sum_n w_n (y_n - mean_y)(x_n - mean_x)^T / wsum``; ``var_x (B,)`` is
    ``sum_n w_n |x_n - mean_x|^2 / wsum``. Everything Umeyama's solution depends on.
    """

    wsum: torch.Tensor
    mean_x: torch.Tensor
    mean_y: torch.Tensor
    cov: torch.Tensor
    var_x: torch.Tensor


def weighted_moments(x: torch.Tensor, y: torch.Tensor, weights: torch.Tensor | None = None, eps: float = 1e-12):
    """:class:`Moments` of ``x, y (B, N, 3)`` with weights ``(B, N)`` >= 0 (None: uniform)."""
    b, n, _ = x.shape
    w = torch.ones(b, n, dtype=x.dtype, device=x.device) if weights is None else weights.to(x.dtype).clamp_min(0)
    wsum = w.sum(1)
    wn = w / wsum.clamp_min(eps)[:, None]
    mx = (wn[..., None] * x).sum(1)
    my = (wn[..., None] * y).sum(1)
    xc, yc = x - mx[:, None], y - my[:, None]
    cov = (wn[..., None] * yc).transpose(1, 2) @ xc
    var_x = (wn * xc.square().sum(-1)).sum(1)
    return Moments(wsum, mx, my, cov, var_x)


def sim3_from_moments(m: Moments, with_scale: bool = True, eps: float = 1e-12) -> Sim3:
    """Umeyama's closed form: ``R`` the proper rotation nearest to ``cov`` (``roma``'s Procrustes,
    with its regularised backward), ``s = tr(R^T cov) / var_x``, ``t = mean_y - s R mean_x``.
    Degenerate rows as described in the module docstring."""
    no_weight = m.wsum <= eps
    degenerate = no_weight | (m.var_x <= eps)
    eye = torch.eye(3, dtype=m.cov.dtype, device=m.cov.device).expand_as(m.cov)
    # A well-posed matrix on degenerate rows (their result is overwritten below).
    # SVD rather than roma's default (Horn) for 3x3: 2x faster at the batch sizes used here
    # (10 to 90 matrices: 0.25 vs 0.49 ms, 0.42 vs 0.72 ms), equal to 1e-6.
    cov = torch.where(degenerate[:, None, None], eye, m.cov)
    if torch.is_grad_enabled() and cov.requires_grad:
        import roma  # imported here: it costs ~3 s at every command start

        R = roma.special_procrustes(cov, method="svd")
    else:  # the same SVD solution, without roma's import (global alignment, inference)
        R = nearest_rotation(cov)
    R = torch.where(degenerate[:, None, None], eye, R)
    if with_scale:
        s = (R * m.cov).sum((1, 2)) / m.var_x.clamp_min(eps)
        s = torch.where(degenerate, torch.ones_like(s), s)
    else:
        s = torch.ones_like(m.wsum)
    t = m.mean_y - s[:, None] * rotate(m.mean_x[:, None], R)[:, 0]
    t = torch.where(no_weight[:, None], torch.zeros_like(t), t)
    return Sim3(s, R, t)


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
    res = sim3_from_moments(weighted_moments(x, y, weights, eps), with_scale, eps)
    return Sim3(res.s[0], res.R[0], res.t[0]) if single else res
