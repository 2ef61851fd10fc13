"""Training state as one atomic file: model, optimizer, counters and RNG in a single
``.safetensors`` (tensors) whose header holds the rest as JSON. Written to a temporary file
and renamed, so a kill at any moment leaves the previous complete state or the new one, never
weights of one step with the optimizer of another. Nothing is unpickled on load.

Tensor names: ``model.<state-dict key>``, ``optim.<param index>.<state key>`` (AdamW:
``step``, ``exp_avg``, ``exp_avg_sq``), ``rng.torch`` (the CPU generator's state).
Header ``mono3r_train``: ``{"step", "epoch", "batch", "config", "param_groups"}``, and
``"model_config"`` (the model's constructor arguments) for the stages whose architecture can
vary (the monocular stage: any MoGe-1 network, a grown backbone included).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from torch import nn

from ..checkpoints.errors import CheckpointError
from ..checkpoints.state_dict import alias_groups, atomic_write, read_safetensors

HEADER_KEY = "mono3r_train"


@dataclass
class Position:
    """Where training stands: optimizer steps taken, the epoch, and batches done in it."""

    step: int = 0
    epoch: int = 0
    batch: int = 0


def save_train_state(
    path, model: nn.Module, opt: torch.optim.Optimizer, pos: Position, config: dict, model_config: dict | None = None
) -> Path:
    aliases = alias_groups(model)
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items() if k not in aliases}
    sd = opt.state_dict()
    for idx, st in sd["state"].items():
        for key, val in st.items():
            t = val if isinstance(val, torch.Tensor) else torch.tensor(val)
            tensors[f"optim.{idx}.{key}"] = t.detach().cpu().contiguous()
    tensors["rng.torch"] = torch.get_rng_state()
    groups = [{k: v for k, v in g.items() if k != "params"} | {"params": g["params"]} for g in sd["param_groups"]]
    header = {"step": pos.step, "epoch": pos.epoch, "batch": pos.batch, "config": config, "param_groups": groups}
    if model_config is not None:
        header["model_config"] = model_config
    meta = {HEADER_KEY: json.dumps(header)}
    return atomic_write(path, lambda tmp: save_file(tensors, tmp, metadata=meta))


def is_train_state(path) -> bool:
    """Whether ``path`` is a training state (a safetensors file with the ``mono3r_train`` header)."""
    try:
        with safe_open(str(path), framework="pt") as f:
            return HEADER_KEY in (f.metadata() or {})
    except (SafetensorError, OSError, ValueError):  # not safetensors: the checkpoint readers say why
        return False


def state_model_config(path) -> dict | None:
    """The ``model_config`` a training state records (see the module docstring), or None."""
    _, meta = read_safetensors(path, prefix="rng.")  # the header, and no model or optimizer tensors
    try:
        header = json.loads(meta[HEADER_KEY])
    except (KeyError, json.JSONDecodeError) as e:
        raise CheckpointError(path, f"not a readable mono3r training state: {e}") from None
    cfg = header.get("model_config")
    if cfg is not None and not isinstance(cfg, dict):
        raise CheckpointError(path, f"model_config in the header is {type(cfg).__name__}, expected an object")
    return cfg


def load_state_weights(path, model: nn.Module) -> nn.Module:
    """Load only the model tensors of the training state ``path`` into ``model`` (strict), for
    starting a new run from another run's weights; its optimizer, position and RNG are ignored."""
    tensors, meta = read_safetensors(path)
    if HEADER_KEY not in meta:
        raise CheckpointError(path, "not a mono3r training state (no mono3r_train header)")
    _load_model_tensors(path, model, tensors)
    return model


def _load_model_tensors(path, model: nn.Module, tensors: dict) -> None:
    model_state = {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
    for alias, canon in alias_groups(model).items():
        if canon in model_state:
            model_state[alias] = model_state[canon]
    try:
        model.load_state_dict(model_state, strict=True)
    except RuntimeError as e:
        raise CheckpointError(path, f"model tensors do not fit this run's model: {str(e)[:400]}") from None


def load_train_state(path, model: nn.Module, opt: torch.optim.Optimizer, config: dict | None = None) -> Position:
    """Restore ``model``, ``opt`` and the torch RNG in place from ``path``; returns the position.

    ``config``: the run's architecture-relevant settings; a state written with other values is
    refused (resuming it would silently train another model)."""
    tensors, meta = read_safetensors(path)
    if HEADER_KEY not in meta:
        raise CheckpointError(path, "not a mono3r training state (no mono3r_train header)")
    try:
        header = json.loads(meta[HEADER_KEY])
        pos = Position(int(header["step"]), int(header["epoch"]), int(header["batch"]))
        groups = header["param_groups"]
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise CheckpointError(path, f"malformed training-state header: {e}") from None
    if config is not None:
        saved = header.get("config", {})
        diff = {k: (saved.get(k), v) for k, v in config.items() if saved.get(k) != v}
        if diff:
            shown = ", ".join(f"{k}: saved {a!r}, now {b!r}" for k, (a, b) in sorted(diff.items())[:6])
            raise CheckpointError(path, f"was written by a run with other settings ({shown}); use another --out")
    _load_model_tensors(path, model, tensors)
    state: dict[int, dict] = {}
    for k, v in tensors.items():
        if k.startswith("optim."):
            _, idx, key = k.split(".", 2)
            state.setdefault(int(idx), {})[key] = v
    if len(groups) != len(opt.param_groups) or any(
        len(g["params"]) != len(h["params"]) for g, h in zip(groups, opt.param_groups)
    ):
        raise CheckpointError(path, "optimizer parameter groups do not match this run's trainable parameters")
    opt.load_state_dict({"state": state, "param_groups": groups})
    torch.set_rng_state(tensors["rng.torch"])
    return pos
