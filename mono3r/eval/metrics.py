"""The paper's metrics: relative pose accuracy (RRA, RTA, mAA) and point-cloud accuracy /
completion after Sim(3) alignment. Float64 throughout.

Pose conventions (``tests/data/parity/metrics/README.md`` documents the public variants):
- frame pairs are ``i < j`` in ``torch.combinations`` order;
- rotation error: angle of ``R_rel,gt^T R_rel,pred`` in the quaternion form
  ``arccos(2 <q_gt, q_pred>^2 - 1)`` (no floor at zero, unlike PyTorch3D's extrapolated arccos);
- translation error: ``arccos(|<t̂_gt, t̂_pred>|)``, sign-agnostic, in ``[0, 90]`` degrees;
- ``translation="camera_i"`` (default; Fast3R, VGGT): the baseline ``c_j - c_i`` in camera i's
  frame; ``"camera_j"`` (Pi3, PoseDiffusion, VGGSfM): ``c_i - c_j`` in camera j's frame;
- RRA@τ / RTA@τ: fraction of pairs with error strictly below τ; mAA@30: area under the
  accuracy curve of ``max(rot, trans)`` with 1° bins (NumPy histogram; ``histc`` variant optional).
"""

from __future__ import annotations

import numpy as np
import torch

from ..geometry.sim3 import umeyama


def _quat(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``(N, 4)`` (w, x, y, z) of rotation matrices ``(N, 3, 3)``, float64."""
    import roma

    q = roma.rotmat_to_unitquat(R)  # (x, y, z, w)
    return torch.cat([q[:, 3:], q[:, :3]], dim=1)


def relative_pose_errors(pred_c2w, gt_c2w, translation: str = "camera_i") -> tuple[np.ndarray, np.ndarray]:
    """Per-pair rotation and translation errors in degrees, pairs ``i < j`` in combinations order."""
    pred = torch.as_tensor(np.asarray(pred_c2w), dtype=torch.float64)
    gt = torch.as_tensor(np.asarray(gt_c2w), dtype=torch.float64)
    if pred.shape != gt.shape or pred.shape[-2:] != (4, 4):
        raise ValueError(
            f"expected matching (N, 4, 4) camera-to-world arrays, got {tuple(pred.shape)}, {tuple(gt.shape)}"
        )
    n = len(gt)
    pairs = torch.combinations(torch.arange(n), 2)
    i, j = pairs[:, 0], pairs[:, 1]

    def rel(c2w):
        R, c = c2w[:, :3, :3], c2w[:, :3, 3]
        rot = R[i].transpose(1, 2) @ R[j]
        if translation == "camera_i":
            t = (R[i].transpose(1, 2) @ (c[j] - c[i])[..., None])[..., 0]
        elif translation == "camera_j":
            t = (R[j].transpose(1, 2) @ (c[i] - c[j])[..., None])[..., 0]
        else:
            raise ValueError(f"translation={translation!r}: expected 'camera_i' or 'camera_j'")
        return rot, t

    rg, tg = rel(gt)
    rp, tp = rel(pred)
    dot = (_quat(rg) * _quat(rp)).sum(1)
    rot_err = torch.rad2deg(torch.arccos((2 * dot * dot - 1).clamp(-1, 1)))
    cos_t = (tg * tp).sum(1).abs() / (tg.norm(dim=1) * tp.norm(dim=1)).clamp_min(1e-15)
    trans_err = torch.rad2deg(torch.arccos(cos_t.clamp(-1, 1)))
    return rot_err.numpy(), trans_err.numpy()


def mean_average_accuracy(err: np.ndarray, max_threshold: int = 30, variant: str = "numpy") -> float:
    """mAA from per-pair ``max(rot, trans)`` errors; ``numpy``: 30 bins of 1°, ``histc``: 31 bins."""
    err = np.asarray(err, dtype=np.float64)
    if variant == "numpy":
        hist, _ = np.histogram(err, bins=np.arange(max_threshold + 1))
    elif variant == "histc":
        hist = torch.histc(torch.as_tensor(err), bins=max_threshold + 1, min=0, max=max_threshold).numpy()
    else:
        raise ValueError(f"variant={variant!r}: expected 'numpy' or 'histc'")
    return float(np.mean(np.cumsum(hist / len(err))))


def pose_metrics(
    pred_c2w,
    gt_c2w,
    translation: str = "camera_i",
    thresholds=(5, 10, 15),
    maa_variant: str = "numpy",
    registered=None,
) -> dict:
    """RRA@τ, RTA@τ and mAA@30 of predicted vs ground-truth ``(N, 4, 4)`` camera-to-world poses.
    ``registered (N,)`` bool: a method's failures (e.g. views COLMAP could not register); every
    pair with such a view counts as 180° off in rotation and translation."""
    if registered is not None:
        registered = np.asarray(registered, bool)
        pred_c2w = np.where(registered[:, None, None], np.asarray(pred_c2w, dtype=np.float64), np.eye(4))
    rot, trans = relative_pose_errors(pred_c2w, gt_c2w, translation)
    if registered is not None:
        i, j = np.triu_indices(len(registered), 1)  # combinations order, as relative_pose_errors
        failed = ~(registered[i] & registered[j])
        rot, trans = np.where(failed, 180.0, rot), np.where(failed, 180.0, trans)
    out = {}
    for t in thresholds:
        out[f"RRA@{t}"] = float(np.mean(rot < t))
    for t in thresholds:
        out[f"RTA@{t}"] = float(np.mean(trans < t))
    out["mAA@30"] = mean_average_accuracy(np.maximum(rot, trans), 30, maa_variant)
    return out


def rotation_angle_deg(r: np.ndarray) -> float:
    """The angle of a rotation matrix ``(3, 3)``, degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))))


def camera_errors(pred_c2w, gt_c2w) -> dict:
    """Per-camera errors after the best global alignment of the predicted cameras to the truth.

    Rotation: the predicted frame is rotated by the rotation closest to ``mean_i R_gt_i R_pred_i^T``
    (projected onto SO(3)); ``rot_deg[i]`` is camera i's remaining angle. Position: camera centres
    mapped by the Umeyama Sim(3) of predicted onto true centres; ``centre_err[i]`` is camera i's
    distance to the truth divided by the true centres' RMS spread about their mean (so 0.05 = 5 %
    of the trajectory's size). Inputs ``(N, 4, 4)`` camera-to-world, ``N >= 2``.
    """
    pred = np.asarray(pred_c2w, dtype=np.float64)
    gt = np.asarray(gt_c2w, dtype=np.float64)
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[1:] != (4, 4) or len(pred) < 2:
        raise ValueError(f"expected matching (N>=2, 4, 4) camera-to-world arrays, got {pred.shape}, {gt.shape}")
    m = sum(g[:3, :3] @ p[:3, :3].T for p, g in zip(pred, gt))
    u, _, vt = np.linalg.svd(m)
    align = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    rot = []
    for p, g in zip(pred, gt):
        rot.append(rotation_angle_deg(g[:3, :3].T @ align @ p[:3, :3]))
    s, R, t = align_sim3(pred[:, :3, 3], gt[:, :3, 3])
    centres = (s * (R @ pred[:, :3, 3].T)).T + t
    spread = np.sqrt(((gt[:, :3, 3] - gt[:, :3, 3].mean(0)) ** 2).sum(1).mean())
    err = np.linalg.norm(centres - gt[:, :3, 3], axis=1) / max(spread, 1e-12)
    return {"rot_deg": np.array(rot), "centre_err": err}


# ----------------------------------------------------------------------------- point clouds
def nearest_distances(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Distance from every ``src`` point to its nearest ``dst`` point (KD-tree)."""
    from scipy.spatial import cKDTree

    return cKDTree(dst).query(src, k=1, workers=-1)[0]


def align_sim3(pred: np.ndarray, gt: np.ndarray, weights: np.ndarray | None = None):
    """Umeyama Sim(3) mapping ``pred (N, 3)`` onto ``gt``; returns ``(s, R, t)`` as float64 arrays."""
    w = None if weights is None else torch.as_tensor(np.asarray(weights, dtype=np.float64))
    s, R, t = umeyama(torch.as_tensor(pred, dtype=torch.float64), torch.as_tensor(gt, dtype=torch.float64), w)
    return float(s), R.numpy(), t.numpy()


def icp_point_to_point(src: np.ndarray, dst: np.ndarray, max_dist: float, iters: int = 30, tol: float = 1e-6):
    """Rigid point-to-point ICP (nearest neighbours within ``max_dist``); returns a 4x4 transform."""
    from scipy.spatial import cKDTree

    tree = cKDTree(dst)
    T = np.eye(4)
    cur = src.copy()
    prev = np.inf
    for _ in range(iters):
        d, idx = tree.query(cur, k=1, distance_upper_bound=max_dist, workers=-1)
        ok = np.isfinite(d)
        if ok.sum() < 3:
            break
        _, R, t = umeyama(torch.as_tensor(cur[ok]), torch.as_tensor(dst[idx[ok]]), with_scale=False)
        step = np.eye(4)
        step[:3, :3], step[:3, 3] = R.numpy(), t.numpy()
        cur = cur @ step[:3, :3].T + step[:3, 3]
        T = step @ T
        rmse = np.sqrt(np.mean(d[ok] ** 2))
        if abs(prev - rmse) < tol:
            break
        prev = rmse
    return T


def estimate_normals(points: np.ndarray, k: int = 30) -> np.ndarray:
    """Unit normals ``(N, 3)`` by PCA over each point's ``k`` nearest neighbours (sign arbitrary)."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(points).query(points, k=min(k, len(points)), workers=-1)
    nb = points[idx] - points[idx].mean(1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    return np.linalg.eigh(cov)[1][:, :, 0]


def accuracy_completion(pred: np.ndarray, gt: np.ndarray, normals: bool = False) -> dict:
    """Mean/median nearest-neighbour distances pred->gt (accuracy) and gt->pred (completion);
    with ``normals``, normal consistency ``nc1`` (pred->gt pairs) and ``nc2`` (gt->pred)."""
    from scipy.spatial import cKDTree

    acc, ia = cKDTree(gt).query(pred, k=1, workers=-1)
    comp, ic = cKDTree(pred).query(gt, k=1, workers=-1)
    out = {
        "acc_mean": float(acc.mean()),
        "acc_med": float(np.median(acc)),
        "comp_mean": float(comp.mean()),
        "comp_med": float(np.median(comp)),
    }
    if normals:
        npd, ngt = estimate_normals(pred), estimate_normals(gt)
        c1 = np.abs((npd * ngt[ia]).sum(1))
        c2 = np.abs((ngt * npd[ic]).sum(1))
        out.update(
            nc1=float(c1.mean()), nc1_med=float(np.median(c1)), nc2=float(c2.mean()), nc2_med=float(np.median(c2))
        )
    return out


def pointcloud_metrics(
    pred,
    gt,
    valid=None,
    conf=None,
    align: str = "umeyama",
    top_fraction: float = 0.15,
    view_id=None,
    icp_max_dist: float | None = None,
    normals: bool = False,
) -> dict:
    """Accuracy / completion of ``pred`` against ``gt`` (``(..., 3)`` arrays, same layout).

    ``align``: ``"umeyama"`` (unweighted Sim(3) on valid points), ``"weighted"`` (confidence
    weights), ``"topk"`` (unweighted on the ``top_fraction`` most confident points of each
    view, Fast3R's protocol: threshold = per-view quantile over all its points), or ``"none"``.
    ``icp_max_dist`` adds point-to-point ICP after the Sim(3).
    """
    pred = np.asarray(pred, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(gt, dtype=np.float64).reshape(-1, 3)
    valid = np.ones(len(gt), bool) if valid is None else np.asarray(valid, bool).reshape(-1)
    conf = None if conf is None else np.asarray(conf, dtype=np.float64).reshape(-1)
    p, g = pred[valid], gt[valid]
    if align == "umeyama":
        s, R, t = align_sim3(p, g)
    elif align == "weighted":
        s, R, t = align_sim3(p, g, conf[valid])
    elif align == "topk":
        views = np.zeros(len(gt), int) if view_id is None else np.asarray(view_id).reshape(-1)
        keep = np.zeros(len(gt), bool)
        for v in np.unique(views):
            sel = views == v
            keep[sel] = conf[sel] >= np.quantile(conf[sel], 1 - top_fraction)
        s, R, t = align_sim3(p, g, keep[valid].astype(np.float64))
    elif align == "none":
        s, R, t = 1.0, np.eye(3), np.zeros(3)
    else:
        raise ValueError(f"align={align!r}: expected umeyama, weighted, topk or none")
    aligned = s * p @ R.T + t
    if icp_max_dist is not None:
        T = icp_point_to_point(aligned, g, icp_max_dist)
        aligned = aligned @ T[:3, :3].T + T[:3, 3]
    return accuracy_completion(aligned, g, normals)


def lower_median(x: np.ndarray, axis: int = 0):
    """``torch.median`` semantics: the lower of the two middle values for an even count."""
    x = np.sort(np.asarray(x), axis=axis)
    return np.take(x, (x.shape[axis] - 1) // 2, axis=axis)


def spann3r_normalize(pred_cam1, gt_world, gt_c2w, valid):
    """Spann3R / CUT3R evaluation normalisation (before their ICP): GT into camera 1, median-z
    shifts removed separately, prediction scaled by the ratio of median distances to the
    per-axis median centre (medians as ``torch.median``: the lower middle value), shifts
    restored, both moved to the world with camera 1's pose.

    ``pred_cam1, gt_world (V, H, W, 3)``, ``gt_c2w (V, 4, 4)``, ``valid (V, H, W)``.
    Returns ``(pred_world, gt_world_roundtrip, info)``.
    """
    pred = np.asarray(pred_cam1, dtype=np.float64)
    gtw = np.asarray(gt_world, dtype=np.float64)
    valid = np.asarray(valid, bool)
    c2w0 = np.asarray(gt_c2w, dtype=np.float64)[0]
    w2c0 = np.linalg.inv(c2w0)
    gt = gtw @ w2c0[:3, :3].T + w2c0[:3, 3]
    gz = lower_median(gt[valid][:, 2])
    pz = lower_median(pred[valid][:, 2])
    gt_s, pr_s = gt.copy(), pred.copy()
    gt_s[..., 2] -= gz
    pr_s[..., 2] -= pz

    def scale(x):
        v = x[valid]
        return lower_median(np.linalg.norm(v - lower_median(v, axis=0), axis=-1))

    gs, ps = scale(gt_s), scale(pr_s)
    pr_s = pr_s * (gs / ps)
    gt_s[..., 2] += gz
    pr_s[..., 2] += gz
    to_world = lambda x: x @ c2w0[:3, :3].T + c2w0[:3, 3]  # noqa: E731
    return to_world(pr_s), to_world(gt_s), {"gt_shift_z": gz, "pred_shift_z": pz, "gt_scale": gs, "pred_scale": ps}


# Surface classes of the synthetic scenes' labels (mono3r.data.synthetic.SURFACE_CLASSES), by name.
REGION_CLASSES = {"rich": 1, "weak": 2, "textureless": 3, "repetitive": 4, "thin": 5}


def median_scale(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> float:
    """``s = median(gt) / median(pred)`` over the valid pixels: per-view median scaling."""
    return float(np.median(gt[valid]) / max(float(np.median(pred[valid])), 1e-12))


def region_depth_metrics(pred_depth, gt_depth, valid, labels=None) -> dict:
    """Depth AbsRel and δ<1.25 per surface class and overall (``absrel@rich`` ... ``absrel@all``,
    ``delta@...``), after per-view median scaling (the scale from all valid pixels of the view).

    Inputs ``(V, H, W)``; ``labels`` holds :data:`REGION_CLASSES` values (None: ``@all`` only).
    Pixels of a class are pooled over the views; a class with no pixel is NaN.
    """
    pred = np.asarray(pred_depth, dtype=np.float64)
    gt = np.asarray(gt_depth, dtype=np.float64)
    valid = np.asarray(valid, bool) & (gt > 0) & np.isfinite(pred)
    scaled = np.zeros_like(pred)
    for v in range(len(pred)):
        if valid[v].any():
            scaled[v] = median_scale(pred[v], gt[v], valid[v]) * pred[v]
    rel = np.abs(scaled - gt) / np.where(gt > 0, gt, 1.0)
    ratio = np.maximum(scaled / np.where(gt > 0, gt, 1.0), gt / np.where(scaled > 0, scaled, 1e-12))
    regions = {"all": valid}
    for name, cls in REGION_CLASSES.items():
        regions[name] = valid & (np.asarray(labels) == cls) if labels is not None else np.zeros_like(valid)
    out = {}
    for name, sel in regions.items():
        out[f"absrel@{name}"] = float(rel[sel].mean()) if sel.any() else float("nan")
        out[f"delta@{name}"] = float((ratio[sel] < 1.25).mean()) if sel.any() else float("nan")
    return out
