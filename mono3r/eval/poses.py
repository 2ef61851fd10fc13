"""Camera poses from a reconstruction: from global alignment (default), or by PnP from each
view's world pointmap (Fast3R's protocol for methods that predict points, not cameras).

PnP: each pixel ``(u + 0.5, v + 0.5)`` of view ``v`` is matched to its predicted world point;
OpenCV's RANSAC PnP (iterative refinement on the inliers) gives world-to-camera, returned as
camera-to-world (OpenCV axes). Needs ``opencv-python-headless`` (``pip install mono3r[pnp]``).
"""

from __future__ import annotations

import numpy as np


def pnp_poses(
    pts3d: np.ndarray,
    K: np.ndarray,
    conf: np.ndarray | None = None,
    top_fraction: float = 0.5,
    reproj_px: float = 5.0,
    iters: int = 200,
    seed: int = 0,
) -> np.ndarray:
    """``pts3d (V, H, W, 3)`` world points, ``K (V, 3, 3)`` pixels -> ``(V, 4, 4)`` cam2world.

    Only the ``top_fraction`` most confident pixels of each view are used (all if ``conf`` is None).
    """
    try:
        import cv2
    except ImportError:
        raise ImportError("PnP pose extraction needs OpenCV: pip install opencv-python-headless") from None
    cv2.setRNGSeed(seed)
    v, h, w, _ = pts3d.shape
    vv, uu = np.mgrid[0:h, 0:w]
    pix = np.stack([uu + 0.5, vv + 0.5], -1).reshape(-1, 2)
    out = np.zeros((v, 4, 4))
    for k in range(v):
        X = pts3d[k].reshape(-1, 3).astype(np.float64)
        ok = np.isfinite(X).all(1)
        if conf is not None:
            c = conf[k].reshape(-1)
            ok &= c >= np.quantile(c[ok], 1 - top_fraction)
        found, rvec, tvec, inliers = cv2.solvePnPRansac(
            X[ok],
            pix[ok],
            K[k].astype(np.float64),
            None,
            iterationsCount=iters,
            reprojectionError=reproj_px,
            flags=cv2.SOLVEPNP_EPNP,
        )
        if not found:
            raise RuntimeError(f"PnP failed for view {k}")
        sel = inliers[:, 0]
        _, rvec, tvec = cv2.solvePnP(
            X[ok][sel],
            pix[ok][sel],
            K[k].astype(np.float64),
            None,
            rvec,
            tvec,
            useExtrinsicGuess=True,
            flags=cv2.SOLVEPNP_ITERATIVE,
        )
        R, _ = cv2.Rodrigues(rvec)
        out[k] = np.eye(4)
        out[k, :3, :3], out[k, :3, 3] = R.T, -R.T @ tvec[:, 0]
    return out
