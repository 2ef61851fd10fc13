"""Rotation helpers for code that needs no gradients through them.

``roma`` (used where a differentiable Procrustes is needed) imports ``torch._dynamo`` when it is
imported, 2-4 s at every command start; global alignment runs forward only, so it uses these.
Rotations act on column vectors (``x' = R x``); axis-angle vectors are in radians.
"""

from __future__ import annotations

import torch


def skew(v: torch.Tensor) -> torch.Tensor:
    """``(..., 3) -> (..., 3, 3)``: the matrix ``[v]x`` with ``[v]x y = v x y``."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v.unbind(-1)
    return torch.stack([z, -w, y, w, z, -x, -y, x, z], -1).reshape(*v.shape[:-1], 3, 3)


def rotvec_to_matrix(v: torch.Tensor) -> torch.Tensor:
    """Axis-angle ``(..., 3)`` -> rotation matrices ``(..., 3, 3)`` (Rodrigues' formula; below an
    angle of 1e-4 rad its series, so tiny angles keep full precision)."""
    theta2 = (v * v).sum(-1)[..., None, None]
    theta = theta2.sqrt()
    small = theta < 1e-4
    safe = torch.where(small, torch.ones_like(theta), theta)
    a = torch.where(small, 1 - theta2 / 6, torch.sin(safe) / safe)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(safe)) / (safe * safe))
    k = skew(v)
    eye = torch.eye(3, dtype=v.dtype, device=v.device)
    return eye + a * k + b * (k @ k)


def nearest_rotation(m: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)``: the proper rotation nearest to ``m`` in the Frobenius norm, i.e. the ``R``
    maximising ``tr(R^T m)``: ``U diag(1, 1, det(U V^T)) V^T`` from the SVD ``m = U S V^T``
    (half-precision input is solved in float32 and returned in its own dtype)."""
    half = m.dtype in (torch.float16, torch.bfloat16)  # (no half-precision SVD or det on CPU)
    with torch.autocast(m.device.type, enabled=False):  # autocast would make the products half again
        u, _, vh = torch.linalg.svd(m.float() if half else m)
        d = torch.linalg.det(u @ vh)
        u = torch.cat([u[..., :2], u[..., 2:] * d[..., None, None]], -1)
        return (u @ vh).to(m.dtype)
