"""Can the pairwise network fit relative pose at all? Train it on a fixed handful of scenes and
watch the relative rotation of exactly those pairs.

    python bench/pose_overfit_probe.py [--init mono3r-mini] [--scenes 6] [--steps 300]

The scenes are training seeds ``0 ..`` (4 views, kinds cycled as in the shipped recipe) and all
their ordered pairs are the whole training set: no crops, no jitter. The whole pairwise network
(the ``--init`` model's pairwise branch) is trained with ``L_pair`` (AdamW, constant lr after a
short warmup, bf16 autocast where native). Every ``--eval-every`` steps it prints one JSON line:
the mean loss since the last line and, per bin of the true angle, the median predicted / true
rotation angle and the median error of the trained pairs (``bench/pair_rotation.py``'s
measure), and the same on ``--heldout`` held-out scenes.

It separates two explanations of a network that turns view 2 by a tenth of the true rotation
(model card): if the fitted pairs' ratio rises to about 1 the network, loss and targets can
express relative pose and what is missing is data and steps; if it stays low even here, the
loss or the architecture stands in the way.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from mono3r.eval.heldout import heldout_scenes, network_images, rotations_by_angle, scene_rotations, training_scenes
from mono3r.geometry.pointmaps import depth_to_world
from mono3r.multiview import make_pairs
from mono3r.multiview.reconstruct import load_model
from mono3r.train.loop import autocast_dtype
from mono3r.train.losses import pair_loss
from mono3r.train.stages import gt_in_view1_frame


def pair_tensors(scenes) -> dict[str, torch.Tensor]:
    """Every ordered pair of every scene as stacked tensors: images ``(P, 3, H, W)`` of both
    views and the ground truth :func:`gt_in_view1_frame` needs."""
    rows: dict[str, list] = {k: [] for k in ("img1", "img2", "pts1", "pts2", "pose1", "pose2", "valid1", "valid2")}
    for views in scenes:
        imgs = network_images(views)
        for i, j in make_pairs(len(views), "complete"):
            for side, k in (("1", i), ("2", j)):
                v = views[k]
                rows["img" + side].append(imgs[k])
                rows["pts" + side].append(torch.from_numpy(depth_to_world(v.depth, v.K, v.cam2world)).float())
                rows["pose" + side].append(torch.from_numpy(v.cam2world).float())
                rows["valid" + side].append(torch.from_numpy(v.valid))
    return {k: torch.stack(v) for k, v in rows.items()}


@torch.no_grad()
def rotation_summary(net, scenes) -> dict:
    """Per true-angle bin: pairs, median predicted / true angle, median error (degrees)."""
    net.eval()
    rot = scene_rotations(net, scenes)
    net.train()
    out = {"err_median_deg": round(float(np.median(rot[:, 2])), 2)}
    for (lo, hi), (pairs, ratio, err) in rotations_by_angle(rot).items():
        out[f"{lo}-{hi}"] = [pairs, round(ratio, 2), round(err, 1)]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--init", default="mono3r-mini", help="checkpoint whose pairwise branch is trained")
    p.add_argument("--scenes", type=int, default=6, help="training scenes fitted (seeds 0 ..)")
    p.add_argument("--heldout", type=int, default=3, help="held-out scenes scored beside them")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=2e-4)
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--eval-every", type=int, default=50)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)

    model = load_model(a.init)
    net = getattr(model, "pairwise", model).float().train().requires_grad_(True)
    fit_scenes, held = training_scenes(a.scenes, 4), heldout_scenes(a.heldout, 4)
    data = pair_tensors(fit_scenes)
    n = len(data["img1"])
    opt = torch.optim.AdamW(net.parameters(), lr=a.lr, betas=(0.9, 0.95), weight_decay=0.0)
    amp = autocast_dtype("auto", torch.device("cpu"))
    rng = np.random.default_rng(a.seed)

    def report(step, losses, t0):
        row = {"step": step, "pairs": n, "loss": round(float(np.mean(losses)), 4) if losses else None}
        row["minutes"] = round((time.time() - t0) / 60, 1)
        row["fitted"] = rotation_summary(net, fit_scenes)
        row["heldout"] = rotation_summary(net, held)
        print(json.dumps(row), flush=True)

    t0, losses = time.time(), []
    report(0, losses, t0)
    order = np.array([], dtype=int)
    for step in range(1, a.steps + 1):
        if len(order) < a.batch_size:
            order = np.concatenate([order, rng.permutation(n)])
        idx, order = torch.as_tensor(order[: a.batch_size]), order[a.batch_size :]
        b = {k: t[idx] for k, t in data.items()}
        gt1, gt2 = gt_in_view1_frame(
            {"camera_pose": b["pose1"], "pts3d": b["pts1"]}, {"camera_pose": b["pose2"], "pts3d": b["pts2"]}
        )
        for g in opt.param_groups:
            g["lr"] = a.lr * min(1.0, step / max(a.warmup, 1))
        with torch.autocast("cpu", dtype=amp or torch.float32, enabled=amp is not None):
            out = net(b["img1"], b["img2"])
        loss = pair_loss(
            out.pts1.float(), out.pts2.float(), out.conf1.float(), out.conf2.float(), gt1, gt2, b["valid1"], b["valid2"]
        )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        losses.append(loss.item())
        if step % a.eval_every == 0 or step == a.steps:
            report(step, losses, t0)
            losses = []
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
