"""Pointmaps <-> depth, intrinsics, poses. OpenCV axes, pixel intrinsics, pixel centres at
``+0.5`` (pixel ``(u, v)`` of an image is the point ``(u + 0.5, v + 0.5)``)."""

from __future__ import annotations

import numpy as np
import torch


def pixel_grid(h: int, w: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """``(H, W, 2)`` pixel-centre coordinates ``(u + 0.5, v + 0.5)``."""
    u = torch.arange(w, dtype=dtype, device=device) + 0.5
    v = torch.arange(h, dtype=dtype, device=device) + 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv], dim=-1)


def depth_to_points(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame points ``(..., H, W, 3)`` from z-depth ``(..., H, W)`` and pixel ``K (..., 3, 3)``."""
    h, w = depth.shape[-2:]
    uv = pixel_grid(h, w, depth.dtype, depth.device)
    fx, fy = K[..., 0, 0, None, None], K[..., 1, 1, None, None]
    cx, cy = K[..., 0, 2, None, None], K[..., 1, 2, None, None]
    x = (uv[..., 0] - cx) / fx * depth
    y = (uv[..., 1] - cy) / fy * depth
    return torch.stack([x, y, depth], dim=-1)


def mirror_points(points: torch.Tensor) -> torch.Tensor:
    """Camera-frame pointmap ``(..., H, W, 3)`` of the left-right mirrored image: columns reversed
    and x negated, what a mirrored camera sees (``cx -> W - cx``), whatever the intrinsics."""
    return points.flip(-2) * points.new_tensor([-1.0, 1.0, 1.0])


def rotate(points: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """``R @ p`` for every point: ``points (..., N, 3)``, ``R (..., 3, 3)`` -> ``(..., N, 3)``.

    An einsum rather than ``points @ R.transpose(-1, -2)``: on this project's CPU it is 3-4x
    faster for contiguous ``(16, 100352, 3)`` batches (isolated measurement).
    """
    return torch.einsum("...nk,...jk->...nj", points, R)


def transform_points(T: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """Apply 4x4 ``T (..., 4, 4)`` to points ``(..., H, W, 3)`` (or ``(..., N, 3)``)."""
    shape = pts.shape
    flat = pts.reshape(*T.shape[:-2], -1, 3)
    out = rotate(flat, T[..., :3, :3]) + T[..., None, :3, 3]
    return out.reshape(shape)


def depth_to_world(depth, K, cam2world) -> np.ndarray:
    """NumPy convenience over :func:`depth_to_points` + :func:`transform_points`: world points
    ``(..., H, W, 3)`` float64 of z-depth ``(..., H, W)``, pixel ``K`` and ``cam2world``."""
    f64 = lambda a: torch.from_numpy(np.array(a, dtype=np.float64))  # noqa: E731  (copies: inputs may be read-only)
    return transform_points(f64(cam2world), depth_to_points(f64(depth), f64(K))).numpy()


def project_points(pts_cam: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Pixel coordinates ``(N, 2)`` (pixel-centre convention) of camera-frame points ``(N, 3)``."""
    uv = pts_cam[..., :2] / pts_cam[..., 2:3]
    return uv * torch.stack([K[0, 0], K[1, 1]]) + K[:2, 2]


def pairs_from_ground_truth(depth, K, cam2world, edges, scales=None, noise=0.0, seed=0):
    """Exact (or noisy) pairwise pointmaps in DUSt3R's layout from known geometry.

    depth ``(V, H, W)``, K ``(V, 3, 3)``, cam2world ``(V, 4, 4)``, edges list of ``(i, j)``.
    Pair ``e = (i, j)``: ``pts1 = s_e (P_i + n)``, ``pts2 = s_e (T_{i<-j} P_j + n)`` with noise
    ``n ~ noise * depth * N(0, 1)``. Returns ``(pts1, pts2)`` each ``(E, H, W, 3)``.
    """
    g = torch.Generator().manual_seed(seed)
    cams = depth_to_points(depth, K)
    e = len(edges)
    scales = torch.ones(e, dtype=depth.dtype) if scales is None else torch.as_tensor(scales, dtype=depth.dtype)
    p1, p2 = [], []
    for k, (i, j) in enumerate(edges):
        T = torch.linalg.inv(cam2world[i]) @ cam2world[j]
        a, b = cams[i], transform_points(T, cams[j])
        if noise:
            a = a + noise * depth[i][..., None] * torch.randn(a.shape, generator=g, dtype=a.dtype)
            b = b + noise * depth[j][..., None] * torch.randn(b.shape, generator=g, dtype=b.dtype)
        p1.append(scales[k] * a)
        p2.append(scales[k] * b)
    return torch.stack(p1), torch.stack(p2)
