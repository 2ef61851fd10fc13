"""Pairwise branch latency on this CPU: full-size DUSt3R, random weights, fp32 and bf16 autocast.

Prints per-pair latency, FLOPs, achieved GFLOP/s and the fraction of the machine's matmul rate
measured in the same run. Usage: ``python bench/pairwise.py [--threads 2] [--reps 3]``.
"""

from __future__ import annotations

import argparse
import contextlib

import torch
from common import count_flops, print_machine, rate_line, rel_err, timeit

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
    rates = print_machine(args.threads)
    for name, kw, (h, w) in CASES:
        net = PairwiseNet(PairwiseConfig(**kw)).eval()
        x1, x2 = torch.rand(1, 3, h, w) * 2 - 1, torch.rand(1, 3, h, w) * 2 - 1
        results = {}
        # bf16-weights last: it casts the transformer in place (heads stay fp32).
        for mode in ("fp32", "bf16-autocast", "bf16-weights"):
            if mode == "bf16-weights":
                net.half_precision_(torch.bfloat16)
            ctx = (
                (lambda: torch.autocast("cpu", dtype=torch.bfloat16))
                if mode == "bf16-autocast"
                else contextlib.nullcontext
            )

            def run(ctx=ctx, net=net, x1=x1, x2=x2):
                with torch.inference_mode(), ctx():
                    return net(x1, x2)

            flops = count_flops(run)
            sec = timeit(run, reps=args.reps)
            results[mode] = run()
            rate = flops / sec / 1e9
            print(
                f"{name:46s} {mode:13s}: {sec:6.3f} s/pair  {flops / 1e9:6.1f} GFLOP  {rate:6.1f} GFLOP/s "
                f"{rate_line(rates, mode, rate)}"
            )
        for mode in ("bf16-autocast", "bf16-weights"):
            a, b = results[mode], results["fp32"]
            print(
                f"{'':46s} {mode} vs fp32 (max|diff|/max|fp32|): pts1 {rel_err(a.pts1, b.pts1):.2e}  "
                f"pts2 {rel_err(a.pts2, b.pts2):.2e}  conf1 {rel_err(a.conf1, b.conf1):.2e}"
            )


if __name__ == "__main__":
    main()
