"""Mono3R per-pair cost by part on this CPU: full-size configuration, random weights, 224x224.

Parts: pairwise encoder (2 images), decoder + DPT heads, monocular branch (2 images), Sim(3)
alignment (2 views), refinement (N = 2). fp32 and bf16 autocast; FLOPs per part.
Usage: ``python bench/mono3r_pair.py [--threads 2] [--reps 3]``.
"""

from __future__ import annotations

import argparse
import contextlib

import torch
from common import count_flops, print_machine, timeit
from monocular import VITL_V1
from pairwise import LARGE

from mono3r.models import MoGeV1, Mono3R, PairwiseConfig, PairwiseNet


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print_machine(args.threads)
    model = Mono3R(PairwiseNet(PairwiseConfig(**LARGE, img_size=(512, 512), head_type="dpt")), MoGeV1(**VITL_V1)).eval()
    # A non-trivial refiner, so the timing is that of real work.
    torch.nn.init.normal_(model.refiner.delta_head[-1].weight, std=1e-3)
    x = torch.rand(2, 3, 224, 224) * 2 - 1
    for mode in ("fp32", "bf16"):
        bench_mode(model, x, mode, args.reps)


def bench_mode(model, x, mode: str, reps: int):
    ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if mode == "bf16" else contextlib.nullcontext
    with torch.inference_mode(), ctx():
        enc = model.pairwise.encode(x)
        mono = model.monocular_prediction(x)
        dec = model.pairwise.decode(enc[:1], enc[1:])
        cache = model.encode_images(x)
    parts = {
        "pairwise encoder (2 img)": lambda: model.pairwise.encode(x),
        "decoder + heads": lambda: model.pairwise.decode(enc[:1], enc[1:]),
        "monocular branch (2 img)": lambda: model.monocular_prediction(x),
        "Sim(3) alignment (2 views)": lambda: _align(mono, dec),
        "refinement (N=2)": lambda: _refine(model, cache, dec),
    }
    total = 0.0
    for name, fn in parts.items():

        def run(fn=fn):
            with torch.inference_mode(), ctx():
                return fn()

        flops = count_flops(run)
        sec = timeit(run, reps=reps)
        total += sec
        print(f"{mode} {name:28s} {sec:7.3f} s  {flops / 1e9:7.1f} GFLOP")
    print(f"{mode} {'total per pair (all parts)':28s} {total:7.3f} s")


def _align(mono, dec):
    from mono3r.geometry import umeyama

    for i, (pts, conf) in enumerate(((dec.pts1, dec.conf1), (dec.pts2, dec.conf2))):
        m = mono[i : i + 1]
        umeyama(m.points.reshape(1, -1, 3), pts.reshape(1, -1, 3), (conf * m.valid).reshape(1, -1))


def _refine(model, cache, dec):
    from mono3r.models.refine import Refiner

    b = 1
    scale = Refiner.pair_scale(dec.pts1, dec.pts2)
    return model.refiner(
        pts=torch.cat([dec.pts1, dec.pts2]),
        mono=torch.cat([cache.mono.points[:1], cache.mono.points[1:]]),
        mono_feat=cache.mono.feature,
        pair_feat=torch.cat([dec.feat1, dec.feat2]),
        conf=torch.cat([dec.conf1, dec.conf2]),
        image=cache.image,
        is_ref_view=torch.tensor([True] * b + [False] * b),
        scale=torch.cat([scale, scale]),
    )


if __name__ == "__main__":
    main()
