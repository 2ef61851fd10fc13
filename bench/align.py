"""Global alignment on ``../shared/bench/ga_case_10v_224.npz``: error vs wall time.

Rebuilds the exact 90 pairwise predictions upstream received, converts the case's integer
pixel convention to ours (pixel centres at +0.5, so the principal point is (112.5, 112.5)),
runs :func:`mono3r.multiview.global_align` and prints, per checkpoint of the iteration
count, the rotation / camera-centre / focal / depth errors the case's README defines.
Upstream: 290 s for 300 Adam iterations, ending at 0.0145° mean rotation error, 0.08 % centre
error, 0.018 % focal error. Also prints the gauge-free mean relative rotation error over all camera pairs ("rel.rot"),
which does not depend on the centre fit. Usage: ``python bench/align.py [--iters 0 5 10]``.
"""

from __future__ import annotations

import argparse
import hashlib
import time
from pathlib import Path

import numpy as np
import torch

from mono3r.geometry import umeyama
from mono3r.multiview.align import PairPredictions, global_align

CASE = Path(__file__).resolve().parents[1].parent / "shared" / "bench" / "ga_case_10v_224.npz"


def load_case(path=CASE):
    d = np.load(path)
    dep = d["gt_depth"].astype(np.float64)
    c2w, K = d["gt_cam2world"], d["gt_K"]
    H, W = dep.shape[1:]
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64), indexing="xy")
    P = np.stack([dep * (u - K[0, 2]) / K[0, 0], dep * (v - K[1, 2]) / K[1, 1], dep], -1)
    p1 = np.empty((len(d["edges"]), H, W, 3), np.float32)
    p2 = np.empty_like(p1)
    for e, (i, j) in enumerate(d["edges"]):
        s = d["pair_scale"][e]
        T = np.linalg.inv(c2w[i]) @ c2w[j]
        Pji = P[j][..., 0:1] * T[:3, 0] + P[j][..., 1:2] * T[:3, 1] + P[j][..., 2:3] * T[:3, 2] + T[:3, 3]
        p1[e] = s * (P[i] + d["noise_step"] * dep[i][..., None] * d["noise_q1"][e])
        p2[e] = s * (Pji + d["noise_step"] * dep[j][..., None] * d["noise_q2"][e])
    c1, c2 = d["conf_lut"][d["conf_code1"]], d["conf_lut"][d["conf_code2"]]
    assert hashlib.sha256(p1.tobytes() + p2.tobytes()).hexdigest() == str(d["check_sha256_pred"])
    pairs = PairPredictions(
        torch.from_numpy(d["edges"]).long(),
        torch.from_numpy(p1),
        torch.from_numpy(p2),
        torch.from_numpy(c1),
        torch.from_numpy(c2),
    )
    return pairs, d


def errors(res, d) -> dict:
    gt = torch.from_numpy(d["gt_cam2world"])
    est = res.cam2world.double()
    sim = umeyama(est[:, :3, 3], gt[:, :3, 3])
    Rfit = sim.R
    rel = gt[:, :3, :3].transpose(1, 2) @ Rfit @ est[:, :3, :3]
    # atan2 form of the rotation angle: precise at small angles
    skew = torch.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]], -1)
    tr = rel[:, 0, 0] + rel[:, 1, 1] + rel[:, 2, 2]
    rot = torch.rad2deg(torch.atan2(skew.norm(dim=-1) / 2, (tr - 1) / 2))
    centres = sim.apply(est[:, :3, 3][None])[0]
    # "spread": mean distance of the GT centres to their centroid (reproduces the README's 0.08 %).
    spread = (gt[:, :3, 3] - gt[:, :3, 3].mean(0)).norm(dim=-1).mean()
    cerr = 100 * (centres - gt[:, :3, 3]).norm(dim=-1) / spread
    ferr = 100 * (res.focals.double() - 250).abs() / 250
    dep = torch.from_numpy(d["gt_depth"]).double()
    derr = ((sim.s * res.depth.double() - dep).abs() / dep).mean()
    i, j = torch.triu_indices(len(gt), len(gt), 1)
    rg = gt[i, :3, :3].transpose(1, 2) @ gt[j, :3, :3]
    re = est[i, :3, :3].transpose(1, 2) @ est[j, :3, :3]
    m = rg.transpose(1, 2) @ re
    skew = torch.stack([m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], -1)
    relrot = torch.rad2deg(torch.atan2(skew.norm(dim=-1) / 2, (m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2] - 1) / 2))
    return {
        "relrot_mean": relrot.mean().item(),
        "rot_mean": rot.mean().item(),
        "rot_max": rot.max().item(),
        "centre_mean": cerr.mean().item(),
        "centre_max": cerr.max().item(),
        "focal_mean": ferr.mean().item(),
        "focal_max": ferr.max().item(),
        "depth_rel": derr.item(),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--iters", type=int, nargs="+", default=[0, 5, 14])
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    pairs, d = load_case()
    pp = torch.full((10, 2), 112.5, dtype=torch.float32)
    print(
        f"{'robust':>6} {'iters':>5} {'time s':>7} {'loss':>8} {'rot° mean/max':>15} {'rel.rot°':>8} "
        f"{'centre % mean/max':>17} {'focal % mean/max':>16} {'depth rel':>9}"
    )
    for robust in (True, False):
        for n in args.iters:
            t = time.perf_counter()
            res = global_align(pairs, iters=n, principal_points=pp, robust=robust)
            sec = time.perf_counter() - t
            e = errors(res, d)
            print(
                f"{robust!s:>6} {n:5d} {sec:7.2f} {res.history[-1]['loss']:8.5f} {e['rot_mean']:6.4f} / "
                f"{e['rot_max']:6.4f} {e['relrot_mean']:8.4f} {e['centre_mean']:7.4f} / {e['centre_max']:6.4f} "
                f"{e['focal_mean']:6.4f} / {e['focal_max']:6.4f} {e['depth_rel']:9.2e}"
            )
    up = type("Upstream", (), {})()
    up.cam2world = torch.from_numpy(d["ref_upstream_ga_cam2world"])
    up.focals = torch.from_numpy(d["ref_upstream_ga_focals"])
    up.depth = torch.from_numpy(d["gt_depth"])
    e = errors(up, d)
    print(
        f"upstream (300 Adam iterations, 290 s here): rot {e['rot_mean']:.4f} / {e['rot_max']:.4f}  rel.rot "
        f"{e['relrot_mean']:.4f}  centre {e['centre_mean']:.4f} / {e['centre_max']:.4f}  focal "
        f"{e['focal_mean']:.4f} / {e['focal_max']:.4f}"
    )


if __name__ == "__main__":
    main()
