"""Pairwise branch latency on this CPU: full-size DUSt3R, random weights, fp32 and bf16 autocast.

Prints per-pair latency, FLOPs, achieved GFLOP/s and the fraction of the machine's matmul rate
measured in the same run, per mode (see ``--help``), and each mode's difference from fp32.
Usage: ``python bench/pairwise.py [--threads 2] [--reps 3] [--modes fp32,fp32-cpu,...]``.
"""

from __future__ import annotations

import argparse

import torch
from common import (
    MODE_HELP,
    MODES,
    count_flops,
    floor_line,
    interleaved,
    layer_floor,
    model_variants,
    print_machine,
    rel_err,
    rel_l2,
)

from mono3r.models import PairwiseConfig, PairwiseNet

LARGE = dict(enc_embed_dim=1024, enc_depth=24, enc_num_heads=16, dec_embed_dim=768, dec_depth=12, dec_num_heads=12)
CASES = [
    ("224 linear (ViTLarge_BaseDecoder_224_linear)", dict(LARGE, img_size=(224, 224), head_type="linear"), (224, 224)),
    ("512x384 dpt (ViTLarge_BaseDecoder_512_dpt)", dict(LARGE, img_size=(512, 512), head_type="dpt"), (384, 512)),
]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=3, help="timed runs per round")
    ap.add_argument("--rounds", type=int, default=3, help="rounds, each after its own matmul-rate measurement")
    ap.add_argument("--modes", default=",".join(MODES), help=MODE_HELP)
    ap.add_argument("--cases", default="0,1", help="0: 224 linear, 1: 512x384 dpt")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print_machine(args.threads)
    modes = args.modes.split(",")
    for case in args.cases.split(","):
        name, kw, (h, w) = CASES[int(case)]
        net = PairwiseNet(PairwiseConfig(**kw)).eval()
        x1, x2 = torch.rand(1, 3, h, w) * 2 - 1, torch.rand(1, 3, h, w) * 2 - 1
        results = {}
        with torch.inference_mode():
            # Counted on the plain model: FlopCounterMode does not see the packed kernels.
            flops = count_flops(lambda net=net, x1=x1, x2=x2: net(x1, x2))
        for mode, net_m, ctx in model_variants(net, modes):

            def run(ctx=ctx, net=net_m, x1=x1, x2=x2):
                with torch.inference_mode(), ctx():
                    return net(x1, x2)

            timing = interleaved(run, mode, args.rounds, args.reps)
            results[mode] = run()
            print(f"{name:46s} {mode:14s}: {timing.line(flops)}")
            print(f"{'':46s} {'':14s}  {floor_line(flops, layer_floor(run, net_m), timing)}")
        for mode in modes[1:] if "fp32" in modes else []:
            a, b = results[mode], results["fp32"]
            print(
                f"{'':46s} {mode} vs fp32, max|diff|/max|fp32| (||diff||/||fp32||): "
                + "  ".join(
                    f"{k} {rel_err(getattr(a, k), getattr(b, k)):.1e} ({rel_l2(getattr(a, k), getattr(b, k)):.1e})"
                    for k in ("pts1", "pts2", "conf1", "conf2")
                )
            )


if __name__ == "__main__":
    main()
