"""3x3 convolutions on this CPU: oneDNN's direct channels-last kernel vs Winograd F(4x4, 3x3)
(:class:`~mono3r.models.cpu_inference.WinogradConv2d`), float32, at the DPT head's and MoGe
head's shapes; then a full-size DPT head with and without its Winograd convs.

Prints, per shape, the median time of each (interleaved rounds), the speed-up and each one's
error against a float64 convolution. Usage: ``python bench/convs.py [--threads 2] [--reps 8]``.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch
from pairwise import LARGE

from mono3r.models import PairwiseConfig, PairwiseNet
from mono3r.models.cpu_inference import WINOGRAD_MIN_CHANNELS, WinogradConv2d, optimize_for_cpu_inference_
from mono3r.models.memory import activations_in_heap

# (C_in, C_out, H = W, batch, padding_mode): DPT at 224 for 2 views, then MoGe v1's head at 224.
SHAPES = [
    (96, 256, 56, 2, "zeros"),
    (192, 256, 28, 2, "zeros"),
    (384, 256, 14, 2, "zeros"),
    (768, 256, 7, 2, "zeros"),
    (256, 256, 56, 2, "zeros"),
    (256, 256, 28, 2, "zeros"),
    (256, 256, 14, 2, "zeros"),
    (256, 128, 112, 2, "zeros"),
    (128, 128, 224, 2, "zeros"),
    (64, 64, 112, 2, "zeros"),
    (64, 128, 128, 1, "replicate"),
    (128, 64, 128, 1, "replicate"),
]


def interleaved_medians(fns: dict, reps: int) -> dict:
    times = {k: [] for k in fns}
    for f in fns.values():
        f()
    for _ in range(reps):
        for k, f in fns.items():
            t = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t)
    return {k: statistics.median(v) for k, v in times.items()}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=8)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"threads={args.threads}, float32, median of {args.reps} interleaved runs")
    with torch.inference_mode(), activations_in_heap():
        for c_in, c_out, s, b, mode in SHAPES:
            conv = torch.nn.Conv2d(c_in, c_out, 3, padding=1, padding_mode=mode)
            x = torch.randn(b, c_in, s, s).contiguous(memory_format=torch.channels_last)
            ref = conv.double()(x.double())
            conv = conv.float()
            wino = WinogradConv2d(conv)
            direct = conv.to(memory_format=torch.channels_last)
            layers = {"direct": direct, "winograd": wino}
            t = interleaved_medians({k: (lambda m=m, x=x: m(x)) for k, m in layers.items()}, args.reps)
            err = {k: ((m(x).double() - ref).abs().max() / ref.abs().max()).item() for k, m in layers.items()}
            print(
                f"{c_in:4d} -> {c_out:4d} at {s:3d}x{s:<3d} x{b} {mode:9s}: direct {1e3 * t['direct']:7.2f} ms, "
                f"Winograd {1e3 * t['winograd']:7.2f} ms (x{t['direct'] / t['winograd']:.2f}); "
                f"error vs float64 {err['direct']:.1e} / {err['winograd']:.1e}"
            )
        net = PairwiseNet(PairwiseConfig(**LARGE, img_size=(512, 512), head_type="dpt")).eval()
        for h, w in ((224, 224), (384, 512)):
            heads = {}
            for name, channels in (("direct", 0), ("winograd", WINOGRAD_MIN_CHANNELS)):
                heads[name] = copy.deepcopy(net.downstream_head1)
                optimize_for_cpu_inference_(heads[name], winograd_min_channels=channels)
            n = (h // 16) * (w // 16)
            tokens = [torch.randn(2, n, 1024)] + [torch.randn(2, n, 768) for _ in range(12)]
            a, b = heads["direct"](tokens, (h, w)), heads["winograd"](tokens, (h, w))
            runs = {k: (lambda m=m, tokens=tokens, hw=(h, w): m(tokens, hw)) for k, m in heads.items()}
            t = interleaved_medians(runs, max(3, args.reps // 2))
            print(
                f"full-size DPT head, 2 views at {h}x{w}: direct convs {1e3 * t['direct']:.0f} ms, Winograd "
                f"{1e3 * t['winograd']:.0f} ms (x{t['direct'] / t['winograd']:.2f}); outputs differ by "
                f"{((a[0] - b[0]).abs().max() / a[0].abs().max()).item():.1e} (raw), "
                f"{((a[1] - b[1]).abs().max() / a[1].abs().max()).item():.1e} (feature) of max"
            )


if __name__ == "__main__":
    main()
