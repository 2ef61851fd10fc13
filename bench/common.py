"""Shared helpers for the bench scripts: matmul roofline, timing, FLOP counting."""

from __future__ import annotations

import statistics
import time

import torch
from torch.utils.flop_counter import FlopCounterMode


def matmul_gflops(
    dtype: torch.dtype, n: int = 2048, reps: int = 10, m: int | None = None, k: int | None = None
) -> float:
    """Median GFLOP/s of an ``(m x k) @ (k x n)`` matmul in ``dtype`` (square ``n`` by default)."""
    m, k = m or n, k or n
    a = torch.randn(m, k).to(dtype)
    b = torch.randn(k, n).to(dtype)
    for _ in range(3):
        a @ b
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t)
    return 2 * m * k * n / statistics.median(times) / 1e9


def machine_rates() -> dict:
    """fp32 / bf16 matmul rates: square 2048^3, and ViT-L-shaped (392 tokens x 1024 -> 4096)."""
    return {
        ("fp32", "square"): matmul_gflops(torch.float32),
        ("bf16", "square"): matmul_gflops(torch.bfloat16),
        ("fp32", "vit"): matmul_gflops(torch.float32, n=4096, m=392, k=1024, reps=20),
        ("bf16", "vit"): matmul_gflops(torch.bfloat16, n=4096, m=392, k=1024, reps=20),
    }


def print_machine(threads: int) -> dict:
    """Measure and print this machine's matmul rates (see :func:`machine_rates`)."""
    rates = machine_rates()
    print(
        f"threads={threads}  matmul GFLOP/s: fp32 square {rates[('fp32', 'square')]:.0f}, ViT-shaped "
        f"{rates[('fp32', 'vit')]:.0f}; bf16 square {rates[('bf16', 'square')]:.0f}, ViT-shaped "
        f"{rates[('bf16', 'vit')]:.0f}"
    )
    return rates


def rate_line(rates: dict, mode: str, achieved: float) -> str:
    kind = "fp32" if mode == "fp32" else "bf16"
    sq, vit = rates[(kind, "square")], rates[(kind, "vit")]
    return f"= {100 * achieved / sq:5.1f}% of {kind} square matmul, {100 * achieved / vit:5.1f}% of ViT-shaped"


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
    return ((a.float() - b.float()).abs().max() / b.float().abs().max()).item()
