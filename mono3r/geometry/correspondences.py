"""Ground-truth patch correspondences between two views of known geometry.

Conventions as in :mod:`mono3r.geometry.pointmaps`: OpenCV axes, ``cam2world`` poses, pixel
intrinsics, pixel ``(u, v)`` covering ``[u, u + 1) x [v, v + 1)`` (centre at ``+0.5``). A ViT
token ``(i, j)`` of patch size ``p`` covers pixels ``[p j, p j + p) x [p i, p i + p)``; tokens are
numbered row-major, ``i * (W / p) + j``, as the patch embeddings lay them out.
"""

from __future__ import annotations

import torch

from .pointmaps import transform_points


def patch_correspondences(
    pts_world: torch.Tensor,
    valid: torch.Tensor,
    world2cam_other: torch.Tensor,
    K_other: torch.Tensor,
    depth_other: torch.Tensor,
    valid_other: torch.Tensor,
    patch: int,
    depth_tolerance: float = 0.05,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Which token of the other view each token of this view sees.

    Each token of this view is represented by its centre pixel ``(p i + p/2, p j + p/2)``: its
    world point is projected into the other view, and the token is matched to the other view's
    token holding that projection, if the point lies in front of that camera, inside its image,
    and is visible there (the other view's depth at that pixel agrees within
    ``depth_tolerance``, relative; both pixels valid).

    Args:
        pts_world: ``(B, H, W, 3)`` this view's world points.
        valid: ``(B, H, W)`` bool, where ``pts_world`` holds.
        world2cam_other: ``(B, 4, 4)`` the other view's world-to-camera transform.
        K_other: ``(B, 3, 3)`` the other view's pixel intrinsics.
        depth_other, valid_other: ``(B, H', W')`` the other view's z-depth and valid mask.
        patch: the token's patch size in pixels (H, W, H', W' multiples of it).

    Returns:
        ``target (B, N)`` long: the other view's token index (``-1`` where unmatched), and
        ``matched (B, N)`` bool, ``N = (H / p) (W / p)``.
    """
    b, h, w = valid.shape
    ho, wo = depth_other.shape[-2:]
    if h % patch or w % patch or ho % patch or wo % patch:
        raise ValueError(f"image sizes {h}x{w} and {ho}x{wo} must be multiples of the patch size {patch}")
    c = patch // 2
    pts = pts_world[:, c::patch, c::patch]  # (B, h/p, w/p, 3): the token centres
    ok = valid[:, c::patch, c::patch].reshape(b, -1)
    cam = transform_points(world2cam_other.to(pts.dtype), pts).reshape(b, -1, 3)
    z = cam[..., 2]
    front = z > 1e-6
    zs = torch.where(front, z, torch.ones_like(z))
    u = cam[..., 0] / zs * K_other[:, None, 0, 0] + K_other[:, None, 0, 2]
    v = cam[..., 1] / zs * K_other[:, None, 1, 1] + K_other[:, None, 1, 2]
    inside = front & (u >= 0) & (u < wo) & (v >= 0) & (v < ho)
    col = torch.where(inside, u, torch.zeros_like(u)).floor().long().clamp(0, wo - 1)
    row = torch.where(inside, v, torch.zeros_like(v)).floor().long().clamp(0, ho - 1)
    flat = row * wo + col
    d = depth_other.reshape(b, -1).gather(1, flat)
    seen = valid_other.reshape(b, -1).gather(1, flat)
    visible = seen & ((z - d).abs() <= depth_tolerance * d.abs())
    matched = ok & inside & visible
    target = (row // patch) * (wo // patch) + col // patch
    return torch.where(matched, target, torch.full_like(target, -1)), matched
