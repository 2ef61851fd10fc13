"""Pairwise branch latency on this CPU: full-size DUSt3R, random weights, fp32 and bf16 autocast.

Prints per-pair latency, FLOPs, achieved GFLOP/s and the fraction of the machine's matmul rate
measured in the same run. Usage: ``python bench/pairwise.py [--threads 2] [--reps 3]``.
"""

from __future__ import annotations

import argparse
import contextlib

import torch
from common import count_flops, matmul_gflops, rel_err, timeit

from mono3r.models import PairwiseConfig, PairwiseNet

LARGE = dict(enc_embed_dim=1024, enc_depth=24, enc_num_heads=16, dec_embed_dim=768, dec_depth=12, dec_num_heads=12)
CASES = [
    ("224 linear (ViTLarge_BaseDecoder_224_linear)", dict(LARGE, img_size=(224, 224), head_type="linear"), (224, 224)),
    ("512x384 dpt (ViTLarge_BaseDecoder_512_dpt)", dict(LARGE, img_size=(512, 512), head_type="dpt"), (384, 512)),
]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    mm32 = matmul_gflops(torch.float32)
    mm16 = matmul_gflops(torch.bfloat16)
    print(f"threads={args.threads}  matmul fp32 {mm32:.0f} GFLOP/s  bf16 {mm16:.0f} GFLOP/s")
    for name, kw, (h, w) in CASES:
        net = PairwiseNet(PairwiseConfig(**kw)).eval()
        x1, x2 = torch.rand(1, 3, h, w) * 2 - 1, torch.rand(1, 3, h, w) * 2 - 1
        results = {}
        for mode in ("fp32", "bf16"):
            ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if mode == "bf16" else contextlib.nullcontext

            def run(ctx=ctx, net=net, x1=x1, x2=x2):
                with torch.inference_mode(), ctx():
                    return net(x1, x2)

            flops = count_flops(run)
            sec = timeit(run, reps=args.reps)
            results[mode] = run()
            rate = flops / sec / 1e9
            roof = mm32 if mode == "fp32" else mm16
            print(
                f"{name:46s} {mode}: {sec:6.3f} s/pair  {flops / 1e9:6.1f} GFLOP  "
                f"{rate:6.1f} GFLOP/s = {100 * rate / roof:5.1f}% of {mode} matmul"
            )
        a, b = results["bf16"], results["fp32"]
        print(
            f"{'':46s} bf16 vs fp32: pts1 {rel_err(a.pts1, b.pts1):.2e}  pts2 {rel_err(a.pts2, b.pts2):.2e}  "
            f"conf1 {rel_err(a.conf1, b.conf1):.2e} (max|diff|/max|fp32|)"
        )


if __name__ == "__main__":
    main()
