"""End-to-end multi-view cost on this CPU: full-size Mono3R (DUSt3R ViT-L/B DPT + MoGe ViT-L +
refiner), random weights, 10 views at 224, complete graph (90 pairs).

Prints: inference time with per-image caching, the same pairs re-encoded per pair as upstream
does (measured on a subset of pairs, extrapolated to all 90), global-alignment time, and peak
RSS. Usage: ``python bench/multiview.py [--dtype fp32|bf16] [--views 10] [--reencode-pairs 6]``.
"""

from __future__ import annotations

import argparse
import resource
import time

import torch
from monocular import VITL_V1
from pairwise import LARGE

from mono3r.models import MoGeV1, Mono3R, PairwiseConfig, PairwiseNet
from mono3r.models.cpu_inference import optimize_for_cpu_inference_
from mono3r.multiview import global_align, make_pairs, run_pairs


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dtype", default="fp32", choices=["fp32", "bf16"])
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--reencode-pairs", type=int, default=6)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--half-heads", action="store_true", help="with --dtype bf16: pairwise heads in bf16 too")
    ap.add_argument("--plain", action="store_true", help="skip optimize_for_cpu_inference_ (what reconstruct does)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    with torch.device("meta"):
        model = Mono3R(PairwiseNet(PairwiseConfig(**LARGE, img_size=(512, 512), head_type="dpt")), MoGeV1(**VITL_V1))
    if args.dtype == "bf16":
        model.half_precision_(torch.bfloat16, heads=args.half_heads)  # allocated in bf16 directly
    model = model.to_empty(device="cpu")
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.02)
    for _, b in model.named_buffers():
        b.fill_(0.5)
    torch.nn.init.normal_(model.refiner.delta_head[-1].weight, std=1e-3)
    model.eval()
    if not args.plain:
        optimize_for_cpu_inference_(model)
    print(
        f"weights loaded ({args.dtype}{' + bf16 pairwise heads' if args.half_heads else ''}; bf16 = transformer "
        "weights in bf16, refiner and monocular head fp32): "
        f"peak RSS {peak_rss_gb():.2f} GB"
    )
    images = torch.rand(args.views, 3, 224, 224) * 2 - 1
    pairs = make_pairs(args.views, "complete")
    timings = {}
    t = time.perf_counter()
    pred = run_pairs(model, images, pairs, batch_size=args.batch_size, progress=False, timings=timings)
    cached = time.perf_counter() - t
    print(
        f"cached inference, {len(pairs)} pairs: {cached:.1f} s  (encode {timings['encode']:.1f} s, "
        f"decode+refine {timings['decode']:.1f} s)"
    )
    # Upstream's way: both images encoded again for every pair (measured on a subset).
    sub = pairs[: args.reencode_pairs]
    t = time.perf_counter()
    with torch.no_grad():
        for i, j in sub:
            model(images[i : i + 1], images[j : j + 1])
    per_pair = (time.perf_counter() - t) / len(sub)
    reencode = per_pair * len(pairs)
    print(
        f"re-encoding per pair: {per_pair:.2f} s/pair -> {reencode:.1f} s for {len(pairs)} pairs "
        f"(extrapolated from {len(sub)}); caching speed-up x{reencode / cached:.2f}"
    )
    pred.conf1.uniform_(1.5, 6)  # random weights give meaningless confidences; make alignment do real work
    pred.conf2.uniform_(1.5, 6)
    t = time.perf_counter()
    global_align(pred, n_views=args.views)
    ga = time.perf_counter() - t
    print(f"global alignment (default 14 iterations): {ga:.1f} s")
    print(f"end to end (cached inference + alignment): {cached + ga:.1f} s; peak RSS {peak_rss_gb():.2f} GB")


if __name__ == "__main__":
    main()
