"""Camera helpers. Conventions: OpenCV axes (x right, y down, z forward); pixel centres at
``+0.5``; *normalised* intrinsics have ``fx, cx`` in units of image width and ``fy, cy`` in
units of image height; pixel intrinsics in pixels."""

from __future__ import annotations

import torch


def normalized_view_plane_uv(
    width: int, height: int, aspect_ratio: float | None = None, dtype=torch.float32, device=None
) -> torch.Tensor:
    """``(height, width, 2)`` pixel-centre grid on the view plane with half-diagonal 1.

    ``u`` spans ``+-a/sqrt(1+a^2) * (W-1)/W`` and ``v`` spans ``+-1/sqrt(1+a^2) * (H-1)/H``
    where ``a`` is the aspect ratio (MoGe's uv channels and focal convention).
    """
    a = width / height if aspect_ratio is None else aspect_ratio
    span_x = a / (1 + a**2) ** 0.5
    span_y = 1 / (1 + a**2) ** 0.5
    u = torch.linspace(-span_x * (width - 1) / width, span_x * (width - 1) / width, width, dtype=dtype, device=device)
    v = torch.linspace(
        -span_y * (height - 1) / height, span_y * (height - 1) / height, height, dtype=dtype, device=device
    )
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv], dim=-1)


def intrinsics_from_focal_center(fx: torch.Tensor, fy: torch.Tensor, cx, cy) -> torch.Tensor:
    """``(..., 3, 3)`` intrinsics from broadcastable focal lengths and principal point."""
    fx = torch.as_tensor(fx)
    fy, cx, cy = (torch.as_tensor(v, dtype=fx.dtype, device=fx.device).expand_as(fx) for v in (fy, cx, cy))
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    return torch.stack([fx, zero, cx, zero, fy, cy, zero, zero, one], dim=-1).unflatten(-1, (3, 3))


def depth_to_points_normalized(depth: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """Unproject ``depth (B, H, W)`` with *normalised* intrinsics ``(B, 3, 3)`` to ``(B, H, W, 3)``
    camera-frame points, sampling pixel centres ``((i + 0.5) / W, (j + 0.5) / H)``."""
    _, h, w = depth.shape
    u = (torch.arange(w, dtype=depth.dtype, device=depth.device) + 0.5) / w
    v = (torch.arange(h, dtype=depth.dtype, device=depth.device) + 0.5) / h
    fx, fy = intrinsics[:, 0, 0, None, None], intrinsics[:, 1, 1, None, None]
    cx, cy = intrinsics[:, 0, 2, None, None], intrinsics[:, 1, 2, None, None]
    x = (u[None, None, :] - cx) / fx
    y = (v[None, :, None] - cy) / fy
    return torch.stack([x * depth, y * depth, depth], dim=-1)
