"""Shared helpers for the bench scripts: matmul roofline, timing, FLOP counting."""

from __future__ import annotations

import contextlib
import copy
import statistics
import time
from dataclasses import dataclass

import torch
from torch.utils.flop_counter import FlopCounterMode

from mono3r.models.cpu_inference import InferenceLayer, optimize_for_cpu_inference_

MODES = ("fp32", "fp32-cpu", "bf16-autocast", "bf16-weights", "bf16-cpu", "bf16-cpu-heads")
# Opt-in (--modes): torch.compile with inductor's freezing pass. Each costs a 40-90 s compile
# on 2 cores; they show how much of the gap to the matmul rate elementwise fusion closes.
COMPILE_MODES = ("fp32-compile", "bf16-compile-heads")
MODE_HELP = (
    "fp32: plain eager; fp32-cpu: + optimize_for_cpu_inference_ (packed GEMM weights, channels-last "
    "convs; what mono3r reconstruct/eval use on CPU); bf16-autocast: torch.autocast; bf16-weights: "
    "half_precision_ (transformer weights cast once); bf16-cpu: half_precision_ + optimize_for_cpu_inference_ "
    "(--dtype bf16); bf16-cpu-heads: half_precision_(heads=True) + optimize_for_cpu_inference_ (--dtype bf16 "
    "--half-heads); opt-in: fp32-compile, bf16-compile-heads (torch.compile, inductor freezing; the first "
    "call's time includes the compile)"
)


def model_variants(model: torch.nn.Module, modes=MODES):
    """Yield ``(mode, model, context)`` per mode; each converted mode gets its own deep copy."""
    for mode in modes:
        m = model if mode in ("fp32", "bf16-autocast") else copy.deepcopy(model)
        if mode.startswith("bf16-") and mode != "bf16-autocast":
            m.half_precision_(torch.bfloat16, heads=mode.endswith("-heads"))
        if "-cpu" in mode:
            optimize_for_cpu_inference_(m)
        if "-compile" in mode:
            m = torch.compile(m, options={"freezing": True})
        ctx = (
            (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if mode == "bf16-autocast" else contextlib.nullcontext
        )
        yield mode, m, ctx
        if m is not model:
            del m


def _own_generator() -> torch.Generator:
    # Rate measurements draw from their own generator: the global one seeds the models' random
    # weights, which must not depend on how many rates were measured before them.
    return torch.Generator().manual_seed(0)


def matmul_gflops(
    dtype: torch.dtype, n: int = 2048, reps: int = 10, m: int | None = None, k: int | None = None
) -> float:
    """Median GFLOP/s of an ``(m x k) @ (k x n)`` matmul in ``dtype`` (square ``n`` by default)."""
    m, k = m or n, k or n
    g = _own_generator()
    a = torch.randn(m, k, generator=g).to(dtype)
    b = torch.randn(k, n, generator=g).to(dtype)
    for _ in range(3):
        a @ b
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t)
    return 2 * m * k * n / statistics.median(times) / 1e9


def cold_weight_gflops(dtype: torch.dtype, layers: int = 24, rows: int = 392, reps: int = 3) -> float:
    """GFLOP/s of ViT-L's ``1024 -> 4096`` linear over ``layers`` distinct weights in turn, as a
    network runs them: each weight comes from memory once per pass instead of from cache."""
    g = _own_generator()
    x = torch.randn(rows, 1024, generator=g).to(dtype)
    ws = [torch.randn(4096, 1024, generator=g).to(dtype) for _ in range(layers)]
    with torch.inference_mode():

        def run():
            for w in ws:
                torch.nn.functional.linear(x, w)

        sec = timeit(run, reps=reps)
    return 2 * rows * 1024 * 4096 * layers / sec / 1e9


def vit_gflops(dtype: torch.dtype) -> float:
    """:func:`matmul_gflops` of ViT-L's MLP input shape: 392 tokens x 1024 -> 4096, one weight."""
    return matmul_gflops(dtype, n=4096, m=392, k=1024, reps=20)


def machine_rates() -> dict:
    """fp32 / bf16 matmul rates: square 2048^3, ViT-L-shaped (392 tokens x 1024 -> 4096) with one
    cached weight, and the same over 24 distinct weights (:func:`cold_weight_gflops`)."""
    return {
        ("fp32", "square"): matmul_gflops(torch.float32),
        ("bf16", "square"): matmul_gflops(torch.bfloat16),
        ("fp32", "vit"): vit_gflops(torch.float32),
        ("bf16", "vit"): vit_gflops(torch.bfloat16),
        ("fp32", "cold"): cold_weight_gflops(torch.float32),
        ("bf16", "cold"): cold_weight_gflops(torch.bfloat16),
    }


def print_machine(threads: int) -> dict:
    """Measure and print this machine's matmul rates (see :func:`machine_rates`)."""
    rates = machine_rates()
    print(
        f"threads={threads}  matmul GFLOP/s: fp32 square {rates[('fp32', 'square')]:.0f}, ViT-shaped "
        f"{rates[('fp32', 'vit')]:.0f} (24 distinct weights: {rates[('fp32', 'cold')]:.0f}); bf16 square "
        f"{rates[('bf16', 'square')]:.0f}, ViT-shaped {rates[('bf16', 'vit')]:.0f} (24 distinct weights: "
        f"{rates[('bf16', 'cold')]:.0f})"
    )
    return rates


@dataclass
class Interleaved:
    """Per-round model time and matmul rates (see :func:`interleaved`)."""

    kind: str  # "fp32" or "bf16": the matmuls the rates were measured in
    first: float  # the untimed first call (for compiled modes: includes the compile)
    seconds: list[float]
    square: list[float]  # GFLOP/s of the square matmul measured right before each round
    vit: list[float]  # GFLOP/s of the ViT-shaped matmul, likewise

    def line(self, flops: float) -> str:
        kind = self.kind
        sec = statistics.median(self.seconds)
        sq = [flops / t / 1e9 / r for t, r in zip(self.seconds, self.square)]
        vit = [flops / t / 1e9 / r for t, r in zip(self.seconds, self.vit)]
        return (
            f"{sec:6.3f} s  {flops / 1e9:6.1f} GFLOP  {flops / sec / 1e9:6.1f} GFLOP/s = "
            f"{100 * statistics.median(sq):5.1f}% [{100 * min(sq):.0f}-{100 * max(sq):.0f}] of {kind} square matmul "
            f"({statistics.median(self.square):.0f}), {100 * statistics.median(vit):5.1f}% of ViT-shaped "
            f"({statistics.median(self.vit):.0f})"
        ) + (f"; first call {self.first:.1f} s" if self.first > 3 * sec else "")


def interleaved(fn, mode: str, rounds: int = 3, reps: int = 3) -> Interleaved:
    """Time ``fn`` in ``rounds`` rounds, measuring the matmul rates of ``mode``'s precision (one
    of :data:`MODES` / :data:`COMPILE_MODES`) right before each: on a shared machine the rate
    drifts by 10-20 % within minutes, so each model time is compared with the rate measured
    beside it (:meth:`Interleaved.line` prints the median ratio and its range over rounds)."""
    kind = "fp32" if mode.startswith("fp32") else "bf16"
    dtype = torch.float32 if kind == "fp32" else torch.bfloat16
    t = time.perf_counter()
    fn()
    out = Interleaved(kind, time.perf_counter() - t, [], [], [])
    for _ in range(rounds):
        out.square.append(matmul_gflops(dtype))
        out.vit.append(vit_gflops(dtype))
        out.seconds.append(timeit(fn, reps=reps, warmup=0))
    return out


def layer_floor(fn, model: torch.nn.Module, reps: int = 3) -> float:
    """Median seconds of ``model``'s linear and conv layers alone, as one call of ``fn`` runs them.

    One call records every such layer's input; the calls are then replayed in their order with
    nothing in between (no attention, norms, activations or copies), each weight still coming
    from memory once per pass. ``flops / (floor * rate)`` bounds the fraction of the matmul rate
    the whole network can reach: the part the GEMM libraries leave, before any other op runs.
    """
    kinds = (torch.nn.Linear, torch.nn.Conv2d, torch.nn.ConvTranspose2d, InferenceLayer)  # packed, Winograd
    calls = []
    hooks = [
        m.register_forward_hook(lambda m, args, out: calls.append((m, args[0])))
        for m in model.modules()
        if isinstance(m, kinds)
    ]
    try:
        fn()
    finally:
        for h in hooks:
            h.remove()

    def replay():
        with torch.inference_mode():
            for m, x in calls:
                m(x)

    return timeit(replay, reps=reps)


def floor_line(flops: float, floor: float, timing: Interleaved) -> str:
    """How far ``timing``'s mode could go if only its linear/conv layers took time."""
    sec, rate = statistics.median(timing.seconds), statistics.median(timing.square)
    return (
        f"linear/conv layers alone {floor:6.3f} s ({100 * floor / sec:.0f}% of the network's time): "
        f"bound {100 * flops / floor / 1e9 / rate:.0f}% of {timing.kind} square matmul"
    )


def timeit(fn, reps: int = 3, warmup: int = 1) -> float:
    """Median wall seconds of ``fn()``."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def count_flops(fn) -> int:
    with FlopCounterMode(display=False) as fc:
        fn()
    return fc.get_total_flops()


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """``max|a - b| / max|b|``: the strict, worst-element measure."""
    return ((a.float() - b.float()).abs().max() / b.float().abs().max()).item()


def rel_l2(a: torch.Tensor, b: torch.Tensor) -> float:
    """``||a - b|| / ||b||`` over all elements."""
    return ((a.float() - b.float()).norm() / b.float().norm()).item()


def heldout_models_cli(doc: str, default_scenes: int, extra=None, sequences: bool = False):
    """Arguments and scenes of the held-out scripts (``monocular_heldout``, ``pairwise_heldout``):
    ``(args, held-out scenes, seen scenes)``, 4 views each, from the eval split and, for
    ``--seen``, the first training scenes from new viewpoints. ``extra(parser)`` adds a
    script's own arguments. With ``sequences``, ``--sequences K ...`` scores the 10-view
    sequences K of the held-out benchmark (``mono3r eval --benchmark synthetic-heldout``)
    instead of the 4-view scenes."""
    import argparse

    from mono3r.data.synthetic import TRAJECTORIES, render_scene
    from mono3r.eval.benchmarks import HELDOUT_SEQUENCES, heldout_sequence
    from mono3r.eval.heldout import KINDS, heldout_scenes, training_scenes

    p = argparse.ArgumentParser(description=doc.split("\n")[0])
    p.add_argument("models", nargs="+")
    p.add_argument("--scenes", type=int, default=default_scenes, help="held-out scenes of 4 views")
    p.add_argument("--seen", type=int, default=6, help="training scenes of 4 views from new viewpoints")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", help="append one record per model (JSON lines)")
    p.add_argument(
        "--light",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="render the held-out scenes lit from this world direction (z up) instead of the one every "
        "training scene is lit from, mono3r.data.synthetic.LIGHT_DIR",
    )
    p.add_argument(
        "--trajectory",
        choices=TRAJECTORIES,
        help="the held-out scenes' camera path (default: each kind's own; pan: the camera turned in place)",
    )
    p.add_argument(
        "--baseline",
        type=float,
        help="with --trajectory pairs or pan: camera spacing as a fraction of the scene's scale (pan: each "
        "turned camera also moves this far)",
    )
    p.add_argument("--kinds", nargs="+", choices=KINDS, default=KINDS, help="held-out scenes of these kinds, in turn")
    if sequences:
        p.add_argument(
            "--sequences",
            type=int,
            nargs="+",
            metavar="K",
            choices=range(HELDOUT_SEQUENCES),
            help="instead of the 4-view scenes: these 10-view sequences of the held-out benchmark (0: the first; "
            "indoor ones are 0, 3, 6, ...)",
        )
    if extra is not None:
        extra(p)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    t0 = time.perf_counter()
    if getattr(a, "sequences", None):
        specs = [heldout_sequence(k) for k in a.sequences]
        held = [render_scene(kind, n_views=10, seed=seed, difficulty=diff) for _, kind, seed, diff in specs]
        what = f"{len(held)} benchmark sequences x 10 views"
    else:
        kinds = tuple(a.kinds)
        held = heldout_scenes(a.scenes, 4, kinds=kinds, light_dir=a.light, trajectory=a.trajectory, baseline=a.baseline)
        what = f"{a.scenes} held-out scenes x 4 views"
    seen = training_scenes(a.seen, 4) if a.seen else []
    print(f"rendered {what} + {a.seen} seen scenes x 4 views in {time.perf_counter() - t0:.1f} s")
    return a, held, seen


def rotation_bins(rot) -> dict:
    """Per bin of the true angle of ``rot (P, 3)`` (:func:`mono3r.eval.heldout.relative_rotations`):
    pairs, median predicted / true angle and median error, rounded for a JSON record."""
    from mono3r.eval.heldout import rotations_by_angle

    return {
        f"true {lo}-{hi} deg": {"pairs": n, "pred/true": round(ratio, 2), "err_median_deg": round(err, 1)}
        for (lo, hi), (n, ratio, err) in rotations_by_angle(rot).items()
    }


def emit(rec: dict, json_path: str | None) -> None:
    """Print one JSON record and, given ``json_path``, append it there as a line."""
    import json

    print(json.dumps(rec), flush=True)
    if json_path:
        with open(json_path, "a") as f:
            f.write(json.dumps(rec) + "\n")
