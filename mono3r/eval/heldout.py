"""Held-out synthetic checks of the models we train (Mono3R-mini and its parts).

Scenes come from the ``eval`` seed range (:mod:`mono3r.data.splits`), never trained on, with
each scene's difficulty drawn from its seed as in training. Metrics:
- monocular: depth AbsRel after a per-image least-squares scale and shift of the predicted
  depth (and, beside it, the same fit weighted by ``1 / d*``), and IoU of the predicted invalid
  region with the true sky;
- pairwise: per-pair depth AbsRel of view 1 (``pts1`` z) after per-view median scaling, and the
  pair's relative rotation: the confidence-weighted Umeyama fit of view 2's own pointmap (``pts1``
  of the pair ``(j, i)``) to its points in view 1's frame (``pts2`` of ``(i, j)``) is
  ``R_{i<-j}``, compared with the truth's ``R_i^T R_j`` (camera-to-world rotations);
- multi-view: RRA/RTA@τ and mAA@30 of the cameras after global alignment, complete graph.
Depth maps are ``(H, W)``; ``valid`` is the ground truth's (False on sky).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..data.splits import EVAL
from ..data.synthetic import SyntheticView, random_difficulty, render_scene
from ..geometry.pointmaps import depth_to_world
from ..geometry.sim3 import umeyama
from ..multiview import global_align, make_pairs, run_pairs
from ..multiview.align import PairPredictions
from .metrics import median_scale, pose_metrics, rotation_angle_deg

KINDS = ("indoor", "object", "outdoor")
ANGLE_BINS = ((0, 10), (10, 30), (30, 60), (60, 180))  # degrees of true relative rotation, [lo, hi)


def heldout_scenes(
    n: int,
    n_views: int,
    first_seed: int = EVAL.start,
    kinds=KINDS,
    size=(224, 224),
    light_dir=None,
    trajectory: str | None = None,
    baseline: float | None = None,
):
    """``n`` scenes of ``n_views`` views, seeds ``first_seed ..`` (all in the eval range), kinds
    cycled; ``light_dir``, ``trajectory`` and ``baseline`` as :func:`~mono3r.data.synthetic.render_scene`
    (None: the usual light, each kind's own camera path)."""
    seeds = range(first_seed, first_seed + n)
    if n and (seeds[0] not in EVAL or seeds[-1] not in EVAL):
        raise ValueError(f"seeds {seeds[0]}..{seeds[-1]} leave the eval range [{EVAL.start}, {EVAL.stop})")
    return [
        render_scene(
            kinds[k % len(kinds)],
            n_views=n_views,
            size=size,
            seed=s,
            difficulty=random_difficulty(s),
            light_dir=light_dir,
            trajectory_kind=trajectory,
            baseline=baseline,
        )
        for k, s in enumerate(seeds)
    ]


def training_scenes(n: int, n_views: int, size=(224, 224)):
    """The first ``n`` training scenes of the shipped recipe (``mono3r synth --kind mixed
    --vary-difficulty --seed 0``: seeds ``0 ..``, kinds cycled as there), seen from ``n_views``
    new viewpoints (the trajectory depends on the view count). Scored beside
    :func:`heldout_scenes` they separate what a model has not learned from what it learned
    only for the scenes it saw."""
    return [
        render_scene(KINDS[s % len(KINDS)], n_views=n_views, size=size, seed=s, difficulty=random_difficulty(s))
        for s in range(n)
    ]


def median_scaled_absrel(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> float:
    """AbsRel ``mean |s d - d*| / d*`` with ``s = median(d*) / median(d)`` over valid pixels."""
    p, g = pred[valid].astype(np.float64), gt[valid].astype(np.float64)
    s = median_scale(p, g, np.ones(len(p), bool))
    return float(np.mean(np.abs(s * p - g) / g))


def scale_shift_fit(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, fit: str = "depth") -> tuple[float, float]:
    """``(a, b)`` of the least-squares fit ``a d + b ≈ d*`` over valid pixels.

    ``fit="depth"`` (the targets' metric) minimises ``sum (a d + b - d*)^2``: every pixel counts
    by its depth error in scene units, so the far pixels steer the fit. ``fit="relative"``
    minimises ``sum ((a d + b - d*) / d*)^2``, the squared version of what AbsRel scores: a view
    that stares at a surface a few centimetres away is no longer fitted to the room behind it.
    """
    if fit not in ("depth", "relative"):
        raise ValueError(f"fit {fit!r}: expected 'depth' or 'relative'")
    p, g = pred[valid].astype(np.float64), gt[valid].astype(np.float64)
    w = 1 / g if fit == "relative" else np.ones_like(g)
    A = np.stack([p, np.ones_like(p)], 1) * w[:, None]
    (a, b), *_ = np.linalg.lstsq(A, g * w, rcond=None)
    return float(a), float(b)


def scale_shift_absrel(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, fit: str = "depth") -> float:
    """AbsRel ``mean |a d + b - d*| / d*`` over valid pixels after :func:`scale_shift_fit`."""
    a, b = scale_shift_fit(pred, gt, valid, fit)
    p, g = pred[valid].astype(np.float64), gt[valid].astype(np.float64)
    return float(np.mean(np.abs(a * p + b - g) / g))


def sky_iou(pred_invalid: np.ndarray, gt_invalid: np.ndarray) -> float:
    """IoU of the predicted and true invalid (sky) regions; 1.0 when both are empty."""
    union = np.logical_or(pred_invalid, gt_invalid).sum()
    return 1.0 if union == 0 else float(np.logical_and(pred_invalid, gt_invalid).sum() / union)


@torch.no_grad()
def predict_monocular(model, views: list[SyntheticView], num_tokens: int | None = None):
    """MoGe-architecture ``model``'s output on the views' images (``[0, 1]``, as MoGe takes them),
    with ``num_tokens`` tokens (None: 196 pixels per token, as the Mono3R pipeline runs it)."""
    img = torch.stack([torch.from_numpy(v.image).permute(2, 0, 1).float() / 255 for v in views])
    h, w = img.shape[-2:]
    return model(img, num_tokens or math.ceil(h * w / 196))


@torch.no_grad()
def evaluate_monocular(model, scenes: list[list[SyntheticView]], num_tokens: int | None = None) -> dict:
    """MoGe-architecture ``model`` on every view: mean AbsRel (scale+shift), the same after the
    relatively weighted fit (``absrel_relative_fit``, :func:`scale_shift_absrel`), and sky IoU
    (over views that have sky in the truth or the prediction); ``absrel_per_view`` and
    ``absrel_relative_fit_per_view`` list both AbsRels view by view, scenes in order."""
    absrel, absrel_rel, ious = [], [], []
    for views in scenes:
        out = predict_monocular(model, views, num_tokens)
        for k, v in enumerate(views):
            depth = out.points[k, ..., 2].numpy()
            absrel.append(scale_shift_absrel(depth, v.depth, v.valid))
            absrel_rel.append(scale_shift_absrel(depth, v.depth, v.valid, fit="relative"))
            pred_inv = out.mask[k].numpy() <= 0.5
            if (~v.valid).any() or pred_inv.any():
                ious.append(sky_iou(pred_inv, ~v.valid))
    return {
        "absrel": float(np.mean(absrel)),
        "absrel_relative_fit": float(np.mean(absrel_rel)),
        "absrel_per_view": absrel,
        "absrel_relative_fit_per_view": absrel_rel,
        "sky_iou": float(np.mean(ious)) if ious else float("nan"),
        "views": len(absrel),
        "views_with_sky": len(ious),
    }


def network_images(views: list[SyntheticView]) -> torch.Tensor:
    """The views' images as the networks take them: ``(V, 3, H, W)`` in ``[-1, 1]``."""
    return torch.stack([torch.from_numpy(v.image).permute(2, 0, 1).float() / 127.5 - 1 for v in views])


def view_batch(views: list[SyntheticView], dtype: torch.dtype = torch.float32) -> dict:
    """The views as one batch in the training layout (:class:`~mono3r.data.dataset.ViewPairDataset`
    collated): ``img`` (:func:`network_images`), ``depthmap``, ``camera_intrinsics``,
    ``camera_pose`` (cam2world), ``pts3d`` (world) in ``dtype``, ``valid_mask``, ``labels``."""
    stack = lambda a: torch.from_numpy(np.stack(a)).to(dtype)  # noqa: E731
    return {
        "img": network_images(views),
        "depthmap": stack([v.depth for v in views]),
        "camera_intrinsics": stack([v.K for v in views]),
        "camera_pose": stack([v.cam2world for v in views]),
        "pts3d": stack([depth_to_world(v.depth, v.K, v.cam2world) for v in views]),
        "valid_mask": torch.from_numpy(np.stack([v.valid for v in views])),
        "labels": torch.from_numpy(np.stack([v.labels for v in views])),
    }


@torch.no_grad()
def score_pairs(model, scenes: list[list[SyntheticView]]) -> tuple[np.ndarray, np.ndarray]:
    """Every ordered pair of each scene (complete graph), stacked over the scenes: ``(P,)``
    AbsRel of view 1's depth after median scaling, and ``(P', 3)`` :func:`relative_rotations`
    (true angle, predicted angle, error; degrees)."""
    vals, rot = [], []
    for views in scenes:
        pred = run_pairs(model, network_images(views), make_pairs(len(views), "complete"), progress=False)
        for e, (i, _) in enumerate(pred.edges.tolist()):
            vals.append(median_scaled_absrel(pred.pts1[e, ..., 2].numpy(), views[i].depth, views[i].valid))
        rot.append(relative_rotations(pred, np.stack([v.cam2world for v in views])))
    return np.asarray(vals, dtype=np.float64), np.concatenate(rot)


def evaluate_pairs(model, scenes: list[list[SyntheticView]]) -> dict:
    """:func:`score_pairs` summed up: mean AbsRel, and the relative rotation's error (degrees:
    median, and the share within 15 degrees)."""
    absrel, rot = score_pairs(model, scenes)
    wide = rot[:, 0] > 10
    return {
        "absrel": float(np.mean(absrel)),
        "pairs": len(absrel),
        "rel_rot_median_deg": float(np.median(rot[:, 2])),
        "rel_rot_within_15deg": float(np.mean(rot[:, 2] < 15)),
        # how much of a wide pair's rotation the network predicts (1: all of it; 0: none)
        "rel_rot_pred_over_true_above_10deg": float(np.median(rot[wide, 1] / rot[wide, 0])) if wide.any() else None,
    }


def relative_rotations(pred: PairPredictions, cam2world: np.ndarray) -> np.ndarray:
    """``(P, 3)`` degrees, per pair ``(i, j)`` whose reverse ``(j, i)`` is also predicted: the angle
    of the true relative rotation ``R_i^T R_j``, the angle of the predicted one ``R_{i<-j}`` (the
    confidence-weighted Umeyama fit of view j's own pointmap, ``pts1`` of ``(j, i)``, to its
    points in view i's frame, ``pts2`` of ``(i, j)``), and the angle between the two.
    ``cam2world (V, 4, 4)``."""
    index = {tuple(e): k for k, e in enumerate(pred.edges.tolist())}
    out = []
    for e, (i, j) in enumerate(pred.edges.tolist()):
        r = index.get((j, i))
        if r is None:
            continue
        w = (pred.conf1[r].reshape(-1) * pred.conf2[e].reshape(-1)).double()
        fit = umeyama(pred.pts1[r].reshape(-1, 3).double(), pred.pts2[e].reshape(-1, 3).double(), w)
        true, est = cam2world[i][:3, :3].T @ cam2world[j][:3, :3], fit.R.numpy()
        out.append((rotation_angle_deg(true), rotation_angle_deg(est), rotation_angle_deg(est.T @ true)))
    return np.asarray(out, dtype=np.float64).reshape(-1, 3)


def scene_rotations(model, scenes: list[list[SyntheticView]]) -> np.ndarray:
    """:func:`relative_rotations` of every ordered pair of every scene, stacked: ``(P, 3)``
    degrees (true angle, predicted angle, error)."""
    return score_pairs(model, scenes)[1]


def rotations_by_angle(rot: np.ndarray, bins=ANGLE_BINS) -> dict[tuple[int, int], tuple[int, float, float]]:
    """Per bin ``[lo, hi)`` of the true angle that holds pairs of ``rot (P, 3)``
    (:func:`relative_rotations`): ``(pairs, median predicted / true angle, median error deg)``.
    A ratio of 1 means the network turns view 2 by the whole rotation, 0 by none of it."""
    out = {}
    for lo, hi in bins:
        sel = (rot[:, 0] >= lo) & (rot[:, 0] < hi)
        if sel.any():
            ratio = float(np.median(rot[sel, 1] / np.maximum(rot[sel, 0], 1e-9)))
            out[(lo, hi)] = (int(sel.sum()), ratio, float(np.median(rot[sel, 2])))
    return out


@torch.no_grad()
def evaluate_multiview(model, scenes: list[list[SyntheticView]], iters: int = 14) -> dict:
    """Cameras after global alignment of the complete graph: mean RRA/RTA@5/10/15 and mAA@30."""
    rows = []
    for views in scenes:
        pred = run_pairs(model, network_images(views), make_pairs(len(views), "complete"), progress=False)
        res = global_align(pred, n_views=len(views), iters=iters)
        rows.append(pose_metrics(res.cam2world.double().numpy(), np.stack([v.cam2world for v in views])))
    out = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    out["sequences"] = len(rows)
    return out
