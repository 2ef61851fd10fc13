"""Monocular branch latency on this CPU: full-size MoGe v1 ViT-L, random weights.

One 224x224 image at 256 tokens (16x16 grid, no resize: Mono3R's setting) and at the default
resolution level 9 (2551 tokens), per mode (see ``--help``); FLOPs, GFLOP/s vs the matmul rate
measured in the same run, and the bf16-vs-fp32 difference.
Usage: ``python bench/monocular.py [--threads 2] [--reps 3] [--skip-default]``.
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

from mono3r.models.monocular import MoGeV1

VITL_V1 = dict(
    encoder="dinov2_vitl14",
    remap_output="exp",
    intermediate_layers=4,
    dim_upsample=[256, 128, 64],
    dim_times_res_block_hidden=2,
    num_res_blocks=2,
    num_tokens_range=[1275, 2551],
    last_conv_channels=32,
    last_conv_size=1,
)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=3, help="timed runs per round")
    ap.add_argument("--rounds", type=int, default=3, help="rounds, each after its own matmul-rate measurement")
    ap.add_argument("--skip-default", action="store_true", help="only the 224x224 / 256-token case")
    ap.add_argument("--modes", default=",".join(MODES), help=MODE_HELP)
    args = ap.parse_args()
    modes = args.modes.split(",")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print_machine(args.threads)
    model = MoGeV1(**VITL_V1).eval()
    x = torch.rand(1, 3, 224, 224)
    cases = [("224x224, 256 tokens", 256)]
    if not args.skip_default:
        cases.append(("224x224, level 9 (2551 tokens)", model.tokens_for_level(9)))
    res = {}
    with torch.inference_mode():
        # Counted on the plain model: FlopCounterMode does not see the packed kernels.
        flops_of = {tokens: count_flops(lambda tokens=tokens: model(x, tokens)) for _, tokens in cases}
    for mode, model_m, ctx in model_variants(model, modes):
        for name, tokens in cases:

            def run(ctx=ctx, tokens=tokens, model_m=model_m):
                with torch.inference_mode(), ctx():
                    return model_m(x, tokens)

            small = tokens <= 256
            timing = interleaved(run, mode, args.rounds if small else 1, args.reps if small else 1)
            res[(mode, name)] = run()
            print(f"{name:32s} {mode:14s}: {timing.line(flops_of[tokens])}")
            if small:
                print(f"{'':32s} {'':14s}  {floor_line(flops_of[tokens], layer_floor(run, model_m), timing)}")
    for name, _ in cases:
        for mode in modes[1:] if "fp32" in modes else []:
            a, b = res[(mode, name)], res[("fp32", name)]
            flips = ((a.mask > 0.5) != (b.mask > 0.5)).float().mean().item()
            print(
                f"{name:32s} {mode} vs fp32, max|diff|/max|fp32| (||diff||/||fp32||): points "
                f"{rel_err(a.points, b.points):.1e} ({rel_l2(a.points, b.points):.1e})  feature "
                f"{rel_err(a.feature, b.feature):.1e} ({rel_l2(a.feature, b.feature):.1e})  "
                f"mask flips {100 * flips:.3f}%"
            )


if __name__ == "__main__":
    main()
