"""Probe: a Mono3R model with each refinement update's rigid shift taken out, on held-out sequences.

    python bench/refiner_rigid_probe.py CKPT --out DIR [--limit 36] [--shard 2/3]

Wraps the model's refiner so that every iterate ``P^n`` of a view becomes
``P^n - mean_pixels(P^n - P^0)``: the refinement may reshape a view but not move it as a whole
against the other (see ``bench/refiner_motion.py``). Then runs the ``synthetic-heldout``
evaluation (``--shard 2/3`` of 36: the 12 outdoor sequences) against the same weights with
refinement off, and prints the summary. A probe of a fix, not a shipped behaviour.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from torch import nn

from mono3r.eval.runner import evaluate, parse_shard
from mono3r.models import Mono3R


class WithoutRigidShift(nn.Module):
    """``refiner`` whose iterates keep each view's mean position (over all pixels)."""

    def __init__(self, refiner: nn.Module):
        super().__init__()
        self.inner = refiner
        self.cfg = refiner.cfg

    @property
    def dtype(self):
        return self.inner.dtype

    def is_identity(self) -> bool:
        return self.inner.is_identity()

    def forward(self, pts, **kw):
        out = self.inner(pts=pts, **kw)
        return [r - (r - pts).mean(dim=(1, 2), keepdim=True) for r in out]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--out", required=True)
    p.add_argument("--limit", type=int, default=36)
    p.add_argument("--shard", default="2/3", help="I/N of the sequences (2/3: the outdoor ones)")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    model = Mono3R.load(a.checkpoint).eval()
    model.refiner = WithoutRigidShift(model.refiner)
    s = evaluate(
        "synthetic-heldout",
        None,
        model,
        a.out,
        baseline="dust3r",
        max_sequences=a.limit,
        name="without rigid shift",
        shard=parse_shard(a.shard),
        progress=False,
    )
    print((Path(a.out) / "summary.md").read_text())
    print(f"total {s['total_time_s']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
