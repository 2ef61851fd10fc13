"""Synthetic renderer throughput on this CPU: frames/s at 224x224 and 512x384 per scene kind
(rendering only, scene construction excluded; and with it, for a 8-view scene).
Usage: ``python bench/synthetic.py [--views 16]``."""

from __future__ import annotations

import argparse
import time

import numpy as np

from mono3r.data.synthetic import DEFAULT_FOV, intrinsics, make_scene, render_scene, render_view, trajectory


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--views", type=int, default=16)
    args = ap.parse_args()
    light = np.array([0.4, 0.3, 0.85]) / np.linalg.norm([0.4, 0.3, 0.85])
    for h, w in ((224, 224), (384, 512)):
        for kind in ("indoor", "object", "outdoor"):
            geo, bounds, diff, rng = make_scene(kind, seed=1)
            poses = trajectory("video" if kind != "object" else "orbit", kind, bounds, args.views, rng)
            K = intrinsics(h, w, DEFAULT_FOV[kind])
            t = time.perf_counter()
            for c2w in poses:
                render_view(geo, c2w, K, h, w, diff, light)
            fps = args.views / (time.perf_counter() - t)
            t = time.perf_counter()
            render_scene(kind, n_views=8, size=(h, w), seed=2)
            fps_scene = 8 / (time.perf_counter() - t)
            print(f"{w}x{h} {kind:8s} {fps:6.1f} frames/s rendering, {fps_scene:6.1f} frames/s incl. scene build")


if __name__ == "__main__":
    main()
