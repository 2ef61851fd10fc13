"""Can the refiner lower the error of ``P^0``? Two probes on a trained Mono3R checkpoint.

    python bench/refiner_probe.py --data DIR [--heldout DIR] [--checkpoint mono3r-mini] \
        [--steps 60] [--lr 1e-3] [--batch-size 4] [--trainable refiner] [--overfit] [--oracle-mono]

- ``--overfit``: train on one fixed batch: shows whether the refiner has the capacity and the
  gradient path to correct ``P^0`` at all (its error should fall well below ``reg_0``).
- default: train on fresh batches of ``--data`` and every 15 steps score a fixed batch of 8
  pairs of ``--heldout`` (other scenes): shows whether what it learns carries over.
- ``--oracle-mono``: the monocular pointmap (and its mask) replaced by the true pointmap of each
  view in its own camera frame, the monocular features kept: what refinement gains when the
  monocular cue is exact, i.e. whether the cue's accuracy or the refinement is the limit.

Prints one JSON line per record: ``reg_0`` is the unweighted regression error of ``P^0`` and
``reg_k`` that of iterate k (see ``mono3r.train.stages.Mono3RTask``); refinement pays off where
``reg_N < reg_0``. Runs in bf16 autocast where the CPU has native bf16.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from mono3r.data import PairDataset
from mono3r.models import Mono3R
from mono3r.models.mono3r import MonoPrediction, decode_and_refine
from mono3r.train import Mono3RTask, StageSpec
from mono3r.train.loop import autocast_dtype
from mono3r.train.stages import TRAINABLE, gt_in_view1_frame, param_groups


def _batch(ds: PairDataset, idx: list[int]):
    items = [ds[i] for i in idx]
    collate = torch.utils.data.default_collate
    return collate([it[0] for it in items]), collate([it[1] for it in items])


def oracle_forward(model: Mono3R, v1: dict, v2: dict):
    """The model on the pair, its monocular pointmaps swapped for each view's true one."""
    b = v1["img"].shape[0]
    both = model.encode_images(torch.cat([v1["img"], v2["img"]]))
    caches = []
    for c, (va, vb) in ((both[:b], (v1, v2)), (both[b:], (v2, v1))):
        own = gt_in_view1_frame(va, vb)[0].to(c.mono.points.dtype)  # va's points in its own frame
        valid = va["valid_mask"].bool()
        points = torch.where(valid[..., None], own, torch.zeros_like(own))
        c.mono = MonoPrediction(points, valid, c.mono.feature)
        caches.append(c)
    return decode_and_refine(model.pairwise, model.refiner, *caches)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", default="mono3r-mini")
    p.add_argument("--data", required=True, help="training pairs (a synthetic dataset folder)")
    p.add_argument("--heldout", help="scored pairs (other scenes); default: --data")
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--trainable", choices=TRAINABLE, default="refiner")
    p.add_argument("--overfit", action="store_true", help="train on one fixed batch")
    p.add_argument("--oracle-mono", action="store_true", help="the true pointmap as the monocular cue")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    m = Mono3R.load(a.checkpoint) if a.checkpoint != "mono3r-mini" else Mono3R.pretrained()
    task = Mono3RTask(StageSpec("mono3r", trainable=a.trainable), m.pairwise, m.monocular, m.refiner)
    cpu = torch.device("cpu")
    amp = autocast_dtype("auto", cpu)
    train_ds = PairDataset(a.data, resolution=(224, 224), seed=0)
    order = torch.randperm(len(train_ds), generator=torch.Generator().manual_seed(3)).tolist()
    held_ds = PairDataset(a.heldout or a.data, resolution=(224, 224), seed=0)
    held = _batch(held_ds, torch.randperm(len(held_ds), generator=torch.Generator().manual_seed(2))[:8].tolist())
    fixed = _batch(train_ds, order[: a.batch_size])
    opt = torch.optim.AdamW(param_groups(task.model, 0.0), lr=a.lr)
    t0 = time.perf_counter()

    def loss(v1, v2):
        if a.oracle_mono:
            return task.loss_of(oracle_forward(task.model, v1, v2), v1, v2, cpu)
        return task.loss(v1, v2, cpu)

    def record(step: int, parts: dict, what: str):
        regs = {k: round(v, 5) for k, v in parts.items() if k.startswith("reg")}
        print(json.dumps({what: step, "s": round(time.perf_counter() - t0), **regs}), flush=True)

    def score(step: int):
        task.model.eval()
        with torch.no_grad(), torch.autocast("cpu", dtype=amp, enabled=amp is not None):
            _, parts = loss(*held)
        task.model.train()
        record(step, parts, "heldout_step")

    task.model.train()
    for step in range(a.steps):
        if not a.overfit and step % 15 == 0:
            score(step)
        v1, v2 = fixed if a.overfit else _batch(train_ds, order[step * a.batch_size : (step + 1) * a.batch_size])
        with torch.autocast("cpu", dtype=amp, enabled=amp is not None):
            total, parts = loss(v1, v2)
        opt.zero_grad()
        total.backward()
        opt.step()
        if a.overfit and (step % 5 == 0 or step == a.steps - 1):
            record(step, parts, "train_step")
    if not a.overfit:
        score(a.steps)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
