"""The launcher of the pretraining stretches: ``python runs/launch.py STAGE OUT THREADS STEPS BUDGET_S``.

STAGE is ``pairwise`` or ``monocular``; the data roots were /work/data/train_a and train_b on the
training machine (see runs/README.md). It calls the same library code as ``mono3r train``, with
a thread count of its own, because two stages ran at once on the 2-core machine.
"""

import json
import sys

import torch

from mono3r.data import DatasetMix, PairDataset
from mono3r.train import MonocularTask, PairwiseTask, StageSpec, TrainConfig, train

stage, out, threads = sys.argv[1], sys.argv[2], int(sys.argv[3])
steps, budget = int(sys.argv[4]), float(sys.argv[5])
torch.set_num_threads(threads)
ds = DatasetMix([PairDataset(f"/work/data/{n}", resolution=(224, 224), seed=0) for n in ("train_a", "train_b")], seed=0)
print("pairs", len(ds), flush=True)
task = PairwiseTask(StageSpec(stage)) if stage == "pairwise" else MonocularTask(StageSpec(stage))
cfg = TrainConfig(
    out=out, steps=steps, batch_size=8, lr=3e-4, warmup=50, save_every=50, log_every=5, time_budget_s=budget
)
r = train(task, ds, cfg, progress=False)
print(json.dumps({k: v for k, v in r.items() if k != "history"}), flush=True)
