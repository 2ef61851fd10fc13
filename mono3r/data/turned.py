"""Pure-rotation training pairs: a view and the same view seen by its camera turned in place.

A camera that turns about its own centre sees the scene through a homography, ``u = K R K^-1 u'``
(``R`` maps the turned camera's axes into the original's: ``x = R x'``), so a pair whose second
view is a warp of the first has exact ground truth from the first view alone: the same world
points, a known relative rotation and no parallax. Every rotation can be drawn, and the network
must find where the content went to get it right. Conventions as everywhere: OpenCV axes,
cam2world poses, pixel intrinsics, pixel centres at ``+0.5``.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry.pointmaps import pixel_grid


def random_turns(
    rng: np.random.Generator, n: int, yaw_deg: float = 35.0, pitch_deg: float = 15.0, roll_deg: float = 5.0
) -> np.ndarray:
    """``(n, 3, 3)`` float64 rotations ``R_y(yaw) R_x(pitch) R_z(roll)``, each angle uniform in
    ``[-max, max]`` degrees: a camera panning (about its y axis, which points down), tilting and,
    a little, rolling, as a hand-held or robot camera turns between frames."""
    yaw, pitch, roll = np.radians(rng.uniform(-1, 1, (3, n)) * np.array([yaw_deg, pitch_deg, roll_deg])[:, None])
    c, s, one, zero = np.cos, np.sin, np.ones(n), np.zeros(n)
    ry = np.stack([c(yaw), zero, s(yaw), zero, one, zero, -s(yaw), zero, c(yaw)], -1).reshape(n, 3, 3)
    rx = np.stack([one, zero, zero, zero, c(pitch), -s(pitch), zero, s(pitch), c(pitch)], -1).reshape(n, 3, 3)
    rz = np.stack([c(roll), -s(roll), zero, s(roll), c(roll), zero, zero, zero, one], -1).reshape(n, 3, 3)
    return ry @ rx @ rz


def turn_views(view: dict, R: torch.Tensor) -> dict:
    """The views of a training batch seen by their cameras turned in place by ``R (B, 3, 3)`` (a tensor or array).

    ``view``: a batch as :class:`~mono3r.data.dataset.ViewPairDataset` collates it (``img
    (B, 3, H, W)`` in ``[-1, 1]``, ``depthmap (B, H, W)``, ``camera_intrinsics (B, 3, 3)``,
    ``camera_pose (B, 4, 4)`` cam2world, ``pts3d (B, H, W, 3)`` world, ``valid_mask (B, H, W)``).
    Returns a new dict: the turned camera's pose is ``cam2world @ [[R, 0], [0, 1]]`` with the same
    intrinsics; its image is bilinear in the original, and mid-grey (0) where the original does not
    reach; its world points are the nearest original pixel's, its depth their z in the turned
    frame, and it is valid where that pixel was (and lies inside the image, in front of the
    camera). Other keys are copied."""
    img, K = view["img"], view["camera_intrinsics"].double()
    b, _, h, w = img.shape
    R = torch.as_tensor(R, dtype=torch.float64)
    if R.shape != (b, 3, 3):
        raise ValueError(f"R {tuple(R.shape)}: expected ({b}, 3, 3), one rotation per view of the batch")
    uv1 = torch.cat([pixel_grid(h, w, torch.float64), torch.ones(h, w, 1, dtype=torch.float64)], -1)
    src = torch.einsum("bij,hwj->bhwi", K @ R @ torch.linalg.inv(K), uv1)  # turned pixel -> original pixel
    ahead = src[..., 2] > 1e-9
    src = src[..., :2] / src[..., 2:].clamp(min=1e-9)
    grid = torch.stack([src[..., 0] / w * 2 - 1, src[..., 1] / h * 2 - 1], -1)
    grid = torch.where(ahead[..., None], grid, torch.full_like(grid, 3.0)).to(img.dtype)  # 3: outside
    inside = ahead & (src[..., 0] >= 0) & (src[..., 0] < w) & (src[..., 1] >= 0) & (src[..., 1] < h)

    out = dict(view)
    out["img"] = F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    # nearest pixel, by index (grid_sample's nearest rounds halves differently across versions)
    col = src[..., 0].floor().clamp(0, w - 1).long()
    row = src[..., 1].floor().clamp(0, h - 1).long()
    flat = (row * w + col).reshape(b, -1)
    pts = torch.gather(view["pts3d"].reshape(b, -1, 3), 1, flat[..., None].expand(-1, -1, 3)).reshape(b, h, w, 3)
    valid = torch.gather(view["valid_mask"].reshape(b, -1), 1, flat).reshape(b, h, w) & inside
    pose = view["camera_pose"].double().clone()
    pose[:, :3, :3] = pose[:, :3, :3] @ R
    w2c = torch.linalg.inv(pose)
    depth = torch.einsum("bj,bhwj->bhw", w2c[:, 2, :3], pts.double()) + w2c[:, 2, None, None, 3]
    valid = valid & (depth > 0)
    out["pts3d"] = torch.where(valid[..., None], pts, torch.zeros_like(pts))
    out["depthmap"] = torch.where(valid, depth, torch.zeros_like(depth)).to(view["depthmap"].dtype)
    out["valid_mask"] = valid
    out["camera_pose"] = pose.to(view["camera_pose"].dtype)
    if view.get("labels") is not None:
        out["labels"] = torch.gather(view["labels"].reshape(b, -1), 1, flat).reshape(b, h, w)
    return out
