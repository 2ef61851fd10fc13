"""Training throughput of each Mono3R-mini stage on this machine: pairs (or images) per second,
float32 vs bf16 autocast, measured in one run, alternating.

    python bench/train_throughput.py [--steps 3] [--batch 4] [--threads 2]

The models are the mini configs (random init); the batch is one rendered synthetic scene's pairs
at 224x224. Prints whether this CPU has native bf16 (AMX / AVX512-BF16): without it, bf16 is
emulated and training picks float32 (``--precision auto``).
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch

from mono3r.data import PairDataset, write_dataset
from mono3r.models.layers.precision import cpu_has_native
from mono3r.train import Mono3RTask, MonocularTask, PairwiseTask, StageSpec
from mono3r.train.loop import collate_views


def make_tasks():
    pw = PairwiseTask(StageSpec("pairwise"))
    mono = MonocularTask(StageSpec("monocular"))
    m3 = Mono3RTask(
        StageSpec("mono3r"), PairwiseTask(StageSpec("pairwise")).model, MonocularTask(StageSpec("monocular")).model
    )
    return {"pairwise": pw, "monocular": mono, "mono3r": m3}


def step_time(task, batch, amp: torch.dtype | None) -> float:
    params = [p for p in task.model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-5)
    t0 = time.perf_counter()
    with torch.autocast("cpu", dtype=amp or torch.float32, enabled=amp is not None):
        loss, _ = task.loss(*batch, torch.device("cpu"))
    opt.zero_grad()
    loss.backward()
    opt.step()
    return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    print(f"threads {a.threads}; native bf16 on this CPU: {cpu_has_native(torch.bfloat16)}")
    with tempfile.TemporaryDirectory() as d:
        write_dataset(d, scenes=1, views=4, kind="indoor", seed=0, progress=False)
        ds = PairDataset(d)
        batch = collate_views([ds[k] for k in range(a.batch)])
    torch.manual_seed(0)
    for name, task in make_tasks().items():
        task.model.train()
        step_time(task, batch, None)  # warm-up
        times = {"fp32": [], "bf16": []}
        for _ in range(a.steps):
            times["fp32"].append(step_time(task, batch, None))
            times["bf16"].append(step_time(task, batch, torch.bfloat16))
        unit = "images" if name == "monocular" else "pairs"
        rates = {k: a.batch / min(v) for k, v in times.items()}
        print(
            f"{name:10s} fp32 {rates['fp32']:6.2f} {unit}/s   bf16 {rates['bf16']:6.2f} {unit}/s   "
            f"bf16/fp32 x{rates['bf16'] / rates['fp32']:.2f}"
        )


if __name__ == "__main__":
    main()
