"""End-to-end multi-view cost on this CPU: full-size Mono3R (DUSt3R ViT-L/B DPT + MoGe ViT-L +
refiner), random weights, 10 views at 224, complete graph (90 pairs).

Runs the pipeline as ``reconstruct`` does with checkpoint files: a
:class:`~mono3r.multiview.StagedModel` (monocular branch first, dropped after its pass; then
the pairwise network, its encoder released after encoding; nothing alive during alignment), each branch
cast (``--dtype bf16``) and converted for CPU inference as it loads. ``--whole`` keeps the
whole model in memory instead. Prints inference and alignment time, the peak RSS after each
phase (the process high-water mark, so each figure includes the phases before it), and the
same pairs re-encoded per pair as upstream does (measured on a subset, extrapolated; run last,
after the pipeline's peak RSS is printed, since it needs the whole model).

Usage: ``python bench/multiview.py [--dtype fp32|bf16] [--half-heads] [--views 10] [--whole]``.
"""

from __future__ import annotations

import argparse
import gc
import resource
import time

import torch
from monocular import VITL_V1
from pairwise import LARGE

from mono3r.models import MoGeV1, Mono3R, PairwiseConfig, PairwiseNet
from mono3r.models.cpu_inference import WINOGRAD_MIN_CHANNELS, optimize_for_cpu_inference_
from mono3r.multiview import StagedModel, global_align, make_pairs, run_pairs


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6


def random_weights_(module: torch.nn.Module, convert: bool, winograd: bool = True) -> torch.nn.Module:
    """Materialise a meta-device module with random weights, as a checkpoint load would."""
    module = module.to_empty(device="cpu")
    for p in module.parameters():
        torch.nn.init.normal_(p, std=0.02)
    for _, b in module.named_buffers():
        b.fill_(0.5)
    module.eval()
    if convert:
        optimize_for_cpu_inference_(module, winograd_min_channels=WINOGRAD_MIN_CHANNELS if winograd else 0)
    return module


def skeleton(args) -> Mono3R:
    """The full-size model on the meta device (no memory), cast as ``--dtype`` asks."""
    with torch.device("meta"):
        model = Mono3R(PairwiseNet(PairwiseConfig(**LARGE, img_size=(512, 512), head_type="dpt")), MoGeV1(**VITL_V1))
    if args.dtype == "bf16":
        model.half_precision_(torch.bfloat16, heads=args.half_heads)
    return model


def staged(args) -> StagedModel:
    convert = not args.plain

    def refiner(net, mono_dim):
        ref = skeleton(args).refiner
        if args.half_heads:
            ref.half_precision_(torch.bfloat16)
        ref = random_weights_(ref, convert)
        torch.nn.init.normal_(ref.delta_head[-1].weight, std=1e-3)
        return ref

    def decode_phase(net):
        if convert:  # as reconstruct: the heads' Winograd convs once the encoder is released
            optimize_for_cpu_inference_(net)
        return net

    return StagedModel(
        lambda: random_weights_(skeleton(args).pairwise, convert, winograd=False),
        lambda: random_weights_(skeleton(args).monocular, convert),
        refiner,
        decode_phase,
    )


def whole(args) -> Mono3R:
    model = random_weights_(skeleton(args), convert=False)
    torch.nn.init.normal_(model.refiner.delta_head[-1].weight, std=1e-3)
    if not args.plain:
        optimize_for_cpu_inference_(model)
    return model


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dtype", default="fp32", choices=["fp32", "bf16"])
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--reencode-pairs", type=int, default=6)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument(
        "--half-heads", action="store_true", help="with --dtype bf16: both branches' heads and the refiner in bf16 too"
    )
    ap.add_argument("--plain", action="store_true", help="skip optimize_for_cpu_inference_ (what reconstruct does)")
    ap.add_argument("--whole", action="store_true", help="whole model in memory instead of a StagedModel")
    ap.add_argument(
        "--errors",
        type=int,
        default=0,
        help="last: N pairs through fp32 and --dtype variants of one model (refiner with random weights), errors",
    )
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(
        f"{args.dtype}{' + bf16 heads (both branches) and refiner' if args.half_heads else ''} (bf16 = transformer "
        f"weights in bf16, heads fp32); {'whole model' if args.whole else 'staged'}; batch {args.batch_size}; "
        f"peak RSS at start {peak_rss_gb():.2f} GB"
    )
    images = torch.rand(args.views, 3, 224, 224) * 2 - 1
    pairs = make_pairs(args.views, "complete")
    model = whole(args) if args.whole else staged(args)
    if args.whole:
        print(f"whole model loaded: peak RSS {peak_rss_gb():.2f} GB")
    timings = {}
    t = time.perf_counter()
    pred = run_pairs(model, images, pairs, batch_size=args.batch_size, progress=False, timings=timings)
    cached = time.perf_counter() - t
    phases = ", ".join(f"{k} {v:.1f} s" for k, v in timings.items())
    loading = sum(v for k, v in timings.items() if k.startswith("load ") or k == "prepare decode")
    cached -= loading  # random initialisation stands in for reading checkpoints: not inference
    print(
        f"cached inference, {len(pairs)} pairs: {cached:.1f} s without weight loading ({phases}); "
        f"peak RSS {peak_rss_gb():.2f} GB"
    )
    if not args.whole:
        model = None  # the staged model: nothing of it stays alive during alignment
    gc.collect()
    pred.conf1.uniform_(1.5, 6)  # random weights give meaningless confidences; make alignment do real work
    pred.conf2.uniform_(1.5, 6)
    t = time.perf_counter()
    global_align(pred, n_views=args.views)
    ga = time.perf_counter() - t
    print(f"global alignment (default 14 iterations): {ga:.1f} s; peak RSS {peak_rss_gb():.2f} GB")
    print(f"end to end (cached inference + alignment): {cached + ga:.1f} s; peak RSS {peak_rss_gb():.2f} GB")
    del pred
    gc.collect()
    if args.reencode_pairs > 0:
        reencode_per_pair(args, model or whole(args), images, pairs, cached)
    if args.errors:
        model = None
        gc.collect()
        print(f"{args.dtype} vs fp32 on {args.errors} pairs:")
        compare_precisions(args, images, pairs[: args.errors])


def reencode_per_pair(args, model, images, pairs, cached: float) -> None:
    """Upstream's way: both images encoded again for every pair (measured on a subset)."""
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


def compare_precisions(args, images, pairs):
    """Relative error of the --dtype variant against fp32 (both converted for CPU), same weights."""
    import copy

    from common import rel_err, rel_l2

    torch.manual_seed(1)
    base = random_weights_(skeleton(argparse.Namespace(dtype="fp32", half_heads=False)), convert=False)
    for p in base.refiner.parameters():  # a refiner that moves the points, so its precision shows
        torch.nn.init.normal_(p, std=0.02)
    half = copy.deepcopy(base)
    if args.dtype == "bf16":
        half.half_precision_(torch.bfloat16, heads=args.half_heads)
    optimize_for_cpu_inference_(base)
    optimize_for_cpu_inference_(half)
    ref = run_pairs(base, images, pairs, batch_size=2, progress=False)
    got = run_pairs(half, images, pairs, batch_size=2, progress=False)
    for k in ("pts1", "pts2", "conf1", "conf2"):
        a, b = getattr(got, k), getattr(ref, k)
        print(f"  {k}: max rel {rel_err(a, b):.2e}, L2 rel {rel_l2(a, b):.2e}")


if __name__ == "__main__":
    main()
