"""The training loop shared by every stage (:mod:`mono3r.train.stages`).

- AdamW with two parameter groups (no weight decay on norms, biases, tokens); linear warmup
  then cosine decay to ``min_lr_ratio * lr``, a pure function of the step (nothing to save).
- bf16 autocast where it is native (CUDA, or a CPU with AMX / AVX512-BF16), float32 otherwise.
- Data order: epoch ``e`` visits ``DatasetMix.epoch_order(e)`` (weights over datasets, fresh
  crops each epoch), split over ranks; a resumed run skips the batches it had done.
- One process, or ``torchrun --nproc_per_node K``: DistributedDataParallel, gloo on CPU, nccl
  on CUDA with ``cuda:LOCAL_RANK``.
- ``OUT/state.safetensors``: model + optimizer + position + RNG as one atomic file
  (:mod:`mono3r.train.state`), every ``save_every`` steps, at the end and when
  ``time_budget_s`` runs out. ``OUT/log.jsonl``: one record per ``log_every`` steps
  (truncated to the saved step on resume); ``OUT/curves.png``: the loss curves.
  ``OUT/model.safetensors``: the stage's model in our checkpoint format, at every save.
Resuming continues exactly: same weights, optimizer moments, data order and RNG as a run that
was never interrupted (on CPU; see ``tests/test_train.py``).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tqdm.auto import tqdm

from ..checkpoints.state_dict import atomic_write
from ..models.layers.precision import cpu_has_native
from .plot import plot_curves
from .stages import Task, param_groups
from .state import Position, load_train_state, save_train_state


@dataclass
class TrainConfig:
    out: str
    steps: int = 1000
    batch_size: int = 4
    lr: float = 3e-4
    min_lr_ratio: float = 0.05
    warmup: int = 100
    weight_decay: float = 0.05
    grad_clip: float = 1.0
    log_every: int = 10
    save_every: int = 200
    time_budget_s: float | None = None
    num_workers: int = 0
    seed: int = 0
    device: str = "cpu"
    precision: str = "auto"  # auto | fp32 | bf16
    # learning rate of what the task trains from scratch (Task.fresh_prefixes: the mono3r stage's
    # refiner, a grown monocular backbone's new blocks) over the base rate
    fresh_lr_mult: float = 1.0


def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Multiplier of the base learning rate for optimizer step ``step`` (0-based)."""
    if step < cfg.warmup:
        return (step + 1) / cfg.warmup
    progress = min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def resolve_device(name: str) -> torch.device:
    """``cpu``, ``cuda`` (``cuda:LOCAL_RANK`` under torchrun) or ``cuda:N``; a clear error when
    CUDA is not there."""
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"--device {name}: this torch build sees no CUDA device")
        if name == "cuda":
            name = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
        dev = torch.device(name)
        torch.cuda.set_device(dev)
        return dev
    if name != "cpu":
        raise ValueError(f"--device {name!r}: expected cpu, cuda or cuda:N")
    return torch.device("cpu")


def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    if precision == "fp32":
        return None
    if precision not in ("auto", "bf16"):
        raise ValueError(f"precision {precision!r}: expected auto, fp32 or bf16")
    native = device.type == "cuda" or cpu_has_native(torch.bfloat16)
    return torch.bfloat16 if (precision == "bf16" or native) else None


def _dist_info() -> tuple[int, int]:
    return int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("RANK", "0"))


def collate_views(batch):
    """Stack a list of ``(view1, view2)`` dicts; non-tensor fields become lists."""
    out = []
    for k in range(2):
        views = [b[k] for b in batch]
        merged = {}
        for key in views[0]:
            vals = [v[key] for v in views]
            merged[key] = torch.stack(vals) if isinstance(vals[0], torch.Tensor) else vals
        out.append(merged)
    return out


def _read_log(path: Path, upto: int) -> list[dict]:
    if not path.is_file():
        return []
    recs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in recs if r["step"] <= upto]


def train(task: Task, dataset, cfg: TrainConfig, resume: bool = True, progress: bool = True) -> dict:
    """Train ``task.model`` on ``dataset`` (a :class:`~mono3r.data.DatasetMix`); returns
    ``{"history": [...], "steps": n, "stopped": "done" | "time budget", "pairs_per_s": x}``."""
    from ..data import DatasetMix

    if not isinstance(dataset, DatasetMix):
        dataset = DatasetMix([dataset], seed=cfg.seed)
    world, rank = _dist_info()
    device = resolve_device(cfg.device)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    model = task.model.to(device)
    groups = param_groups(model, cfg.weight_decay, cfg.fresh_lr_mult, task.fresh_prefixes())
    if not any(g["params"] for g in groups):
        raise ValueError("nothing to train: every parameter is frozen")
    opt = torch.optim.AdamW(groups, lr=cfg.lr, betas=(0.9, 0.95))
    arch = {"stage": task.spec.to_dict(), "batch_size": cfg.batch_size, "world_size": world, "seed": cfg.seed}
    state_path, log_path = out / "state.safetensors", out / "log.jsonl"
    pos = Position()
    if resume and state_path.is_file():
        pos = load_train_state(state_path, model, opt, arch)
        model.to(device)
    history = _read_log(log_path, pos.step) if rank == 0 else []
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write(log_path, lambda t: Path(t).write_text("".join(json.dumps(r) + "\n" for r in history)))
    task.net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model
    model.train()
    amp = autocast_dtype(cfg.precision, device)
    per_rank = cfg.batch_size
    if dataset.epoch_size // world < per_rank:
        raise ValueError(f"an epoch of {dataset.epoch_size} pairs is smaller than one batch of {per_rank} per rank")
    bar = tqdm(total=cfg.steps, initial=pos.step, desc=f"train {task.kind()}", disable=not progress or rank != 0)
    t0, pairs_done, stopped = time.perf_counter(), 0, "done"
    last_save = pos.step
    log_file = open(log_path, "a") if rank == 0 else None
    try:
        while pos.step < cfg.steps and stopped == "done":
            order = dataset.epoch_order(pos.epoch)[rank::world]
            batches = [order[i : i + per_rank] for i in range(0, len(order) - per_rank + 1, per_rank)]
            dataset.set_epoch(pos.epoch)
            loader = torch.utils.data.DataLoader(
                dataset,
                batch_sampler=batches[pos.batch :],
                num_workers=cfg.num_workers,
                collate_fn=collate_views,
            )
            for v1, v2 in loader:
                lr = cfg.lr * lr_factor(pos.step, cfg)
                for g in opt.param_groups:
                    g["lr"] = lr * g.get("lr_mult", 1.0)
                task.seed, task.step = cfg.seed, pos.step
                with torch.autocast(device.type, dtype=amp or torch.float32, enabled=amp is not None):
                    loss, parts = task.loss(v1, v2, device)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                gnorm = torch.nn.utils.clip_grad_norm_([p for g in groups for p in g["params"]], cfg.grad_clip)
                opt.step()
                pos.step += 1
                pos.batch += 1
                pairs_done += per_rank * world
                bar.update(1)
                if rank == 0 and (pos.step % cfg.log_every == 0 or pos.step == cfg.steps):
                    rec = {
                        "step": pos.step,
                        "loss": loss.item(),
                        **parts,
                        "lr": lr,
                        "grad_norm": float(gnorm),
                        "epoch": pos.epoch,
                        "time_s": round(time.perf_counter() - t0, 2),
                    }
                    history.append(rec)
                    log_file.write(json.dumps(rec) + "\n")
                    log_file.flush()
                    bar.set_postfix(loss=f"{rec['loss']:.4f}")
                over_budget = cfg.time_budget_s is not None and time.perf_counter() - t0 > cfg.time_budget_s
                if over_budget:
                    stopped = "time budget"
                if pos.step % cfg.save_every == 0 or pos.step == cfg.steps or over_budget:
                    _save(task, opt, pos, arch, out, history, rank)
                    last_save = pos.step
                if pos.step >= cfg.steps or over_budget:
                    break
            else:
                pos.epoch, pos.batch = pos.epoch + 1, 0
    finally:
        bar.close()
        if log_file:
            log_file.close()
    if last_save != pos.step:
        _save(task, opt, pos, arch, out, history, rank)
    if world > 1:
        torch.distributed.barrier()
    dt = time.perf_counter() - t0
    return {"history": history, "steps": pos.step, "stopped": stopped, "pairs_per_s": pairs_done / max(dt, 1e-9)}


def _save(task: Task, opt, pos: Position, arch: dict, out: Path, history: list, rank: int) -> None:
    if rank != 0:
        return
    save_train_state(out / "state.safetensors", task.model, opt, pos, arch, task.model_config())
    task.export(out / "model.safetensors")
    atomic_write(out / "run.json", lambda t: Path(t).write_text(json.dumps({"position": asdict(pos), **arch})))
    if history:
        plot_curves(history, out / "curves.png", title=f"{task.kind()} stage")
