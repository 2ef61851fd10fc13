"""Training Mono3R as the paper does: MoGe frozen; the last two decoder blocks of each view,
both heads and the refiner trained with ``L_pair + L_refine``.

Runs in one process, or under ``torchrun --nproc_per_node K`` (DistributedDataParallel; gloo
on CPU, nccl on CUDA; each rank reads a disjoint shard of the pairs). Checkpoints are our
safetensors format (``model.save``) plus a tensors-only optimizer state, both written
atomically; ``resume`` continues from the latest.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tqdm.auto import tqdm

from ..checkpoints.state_dict import atomic_write
from ..models import Mono3R
from .losses import mono3r_loss


@dataclass
class TrainConfig:
    out: str
    steps: int = 1000
    batch_size: int = 4
    lr: float = 1e-4
    weight_decay: float = 0.05
    decoder_blocks: int = 2
    log_every: int = 10
    save_every: int = 500
    num_workers: int = 0
    seed: int = 0
    device: str = "cpu"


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


def gt_in_view1_frame(view1: dict, view2: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Both views' world points expressed in view 1's camera frame ``(B, H, W, 3)``."""
    w2c = torch.linalg.inv(view1["camera_pose"].double())
    out = []
    for v in (view1, view2):
        p = v["pts3d"].double()
        out.append((p @ w2c[:, None, :3, :3].transpose(-1, -2) + w2c[:, None, None, :3, 3]).float())
    return out[0], out[1]


def _dist_info():
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    return world, rank


def train(model: Mono3R, dataset, cfg: TrainConfig, resume: bool = True, progress: bool = True) -> dict:
    """Train ``model`` on ``dataset`` (yields ``(view1, view2)``); returns the loss history."""
    world, rank = _dist_info()
    device = torch.device(cfg.device)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    torch.manual_seed(cfg.seed + rank)
    out = Path(cfg.out)
    model = model.to(device)
    params = model.set_trainable(cfg.decoder_blocks)
    model.train()
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, history = 0, []
    state_path = out / "train_state.pt"
    if resume and state_path.is_file() and (out / "last.safetensors").is_file():
        from ..checkpoints.mono3r import load_mono3r

        model.load_state_dict(load_mono3r(out / "last.safetensors").state_dict())
        state = torch.load(state_path, weights_only=True)
        opt.load_state_dict(state["optimizer"])
        step, history = int(state["step"]), json.loads((out / "history.json").read_text())
    net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model
    sampler = (
        torch.utils.data.DistributedSampler(dataset, world, rank, seed=cfg.seed)
        if world > 1
        else torch.utils.data.RandomSampler(dataset, generator=torch.Generator().manual_seed(cfg.seed))
    )
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=cfg.batch_size,
        sampler=sampler,
        drop_last=True,
        num_workers=cfg.num_workers,
        collate_fn=collate_views,
    )
    if len(loader) == 0:
        raise ValueError(f"dataset of {len(dataset)} pairs is smaller than one batch of {cfg.batch_size} per rank")
    bar = tqdm(total=cfg.steps, initial=step, desc="train", disable=not progress or rank != 0, unit="step")
    t0 = time.perf_counter()
    epoch = 0
    while step < cfg.steps:
        if world > 1:
            sampler.set_epoch(epoch)
        for v1, v2 in loader:
            if step >= cfg.steps:
                break
            gt1, gt2 = gt_in_view1_frame(v1, v2)
            outp = net(v1["img"].to(device), v2["img"].to(device))
            loss = mono3r_loss(
                outp, gt1.to(device), gt2.to(device), v1["valid_mask"].to(device), v2["valid_mask"].to(device)
            )
            opt.zero_grad(set_to_none=True)
            loss.total.backward()
            opt.step()
            step += 1
            bar.update(1)
            rec = {
                "step": step,
                "loss": loss.total.item(),
                "pair": loss.pair.item(),
                "refine": float(loss.refine.detach()),
                "time": time.perf_counter() - t0,
            }
            history.append(rec)
            if rank == 0 and step % cfg.log_every == 0:
                bar.set_postfix(loss=f"{rec['loss']:.4f}")
            if rank == 0 and (step % cfg.save_every == 0 or step == cfg.steps):
                save_state(model, opt, step, history, out, cfg)
        epoch += 1
    bar.close()
    if world > 1:
        torch.distributed.barrier()
    return {"history": history, "steps": step}


def save_state(model: Mono3R, opt, step: int, history: list, out: Path, cfg: TrainConfig) -> None:
    out.mkdir(parents=True, exist_ok=True)
    model.save(out / "last.safetensors")
    state = {"step": torch.tensor(step), "optimizer": opt.state_dict()}
    atomic_write(out / "train_state.pt", lambda t: torch.save(state, t))
    atomic_write(out / "history.json", lambda t: Path(t).write_text(json.dumps(history)))
    atomic_write(out / "train_config.json", lambda t: Path(t).write_text(json.dumps(asdict(cfg), indent=2)))
