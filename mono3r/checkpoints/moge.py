"""Reader for MoGe checkpoints: the released ``model.pt`` (``{'model_config', 'model'}``).

Loaded with ``weights_only=True`` and **strictly** (upstream v2 uses ``strict=False``, so a wrong
config can silently "load" there; here every missing or unexpected key is an error).
Legacy v1 config keys are translated as upstream does: ``trained_area_range [a, b]`` becomes
``num_tokens_range [a // 196, b // 196]``; ``output_mask`` and ``split_head`` are ignored.
"""

from __future__ import annotations

import inspect
import warnings
from pathlib import Path

import torch

from ..models.monocular import MoGeV1, MoGeV2
from .errors import CheckpointError, safe_torch_load
from .registry import resolve_checkpoint
from .state_dict import load_strict, read_ours, save_ours
from .validate import MOGE_V1_FIELDS, MOGE_V2_FIELDS, check_config, excerpt

_LEGACY_IGNORED = {"output_mask", "split_head"}


def _accepted(cls) -> set[str]:
    return set(inspect.signature(cls.__init__).parameters) - {"self"}


def moge_version(path, config: dict, state: dict) -> int:
    if isinstance(config.get("encoder"), dict) or any(k.startswith("encoder.backbone.") for k in state):
        return 2
    if isinstance(config.get("encoder"), str) or any(k.startswith("backbone.") for k in state):
        return 1
    raise CheckpointError(path, "cannot tell MoGe v1 from v2: no 'encoder' in model_config and no backbone keys")


def checked_model_config(path, version, config) -> dict:
    """A MoGe ``model_config`` (from ``model.pt``, our header or a Mono3R file), type- and
    range-checked (:data:`MOGE_V1_FIELDS` / :data:`MOGE_V2_FIELDS`), then translated."""
    if version not in (1, 2) or isinstance(version, bool):
        raise CheckpointError(path, f"MoGe version = {excerpt(version)}: expected 1 or 2")
    check_config(path, config, MOGE_V1_FIELDS if version == 1 else MOGE_V2_FIELDS, f"MoGe v{version} model_config")
    return translate_config(path, version, config)


def translate_config(path, version: int, config: dict) -> dict:
    cfg = dict(config)
    if version == 1 and "trained_area_range" in cfg:
        a, b = cfg.pop("trained_area_range")
        cfg.setdefault("num_tokens_range", [a // 14**2, b // 14**2])
    cls = MoGeV1 if version == 1 else MoGeV2
    unknown = set(cfg) - _accepted(cls)
    ignored = unknown & _LEGACY_IGNORED
    unknown -= _LEGACY_IGNORED
    for k in ignored:
        cfg.pop(k)
    if unknown:
        names = ", ".join(excerpt(k, 30) for k in sorted(unknown)[:8])
        warnings.warn(f"{path}: ignoring unknown MoGe v{version} config keys {names}", stacklevel=3)
        for k in unknown:
            cfg.pop(k)
    return cfg


def build_monocular(path, version: int, config: dict, state: dict) -> MoGeV1 | MoGeV2:
    cls = MoGeV1 if version == 1 else MoGeV2
    try:
        with torch.device("meta"):
            model = cls(**config)
    except (TypeError, ValueError) as e:
        raise CheckpointError(path, f"invalid MoGe v{version} model_config: {e}") from None
    load_strict(path, model, state)
    return model.eval()


def read_moge_pt(path, ckpt: dict | None = None) -> tuple[int, dict, dict]:
    ckpt = safe_torch_load(path) if ckpt is None else ckpt
    if set(ckpt) != {"model_config", "model"}:
        raise CheckpointError(
            path, f"expected exactly keys 'model_config' and 'model' (MoGe model.pt), found {sorted(ckpt)}"
        )
    config, state = ckpt["model_config"], ckpt["model"]
    if not isinstance(config, dict) or not isinstance(state, dict):
        raise CheckpointError(path, "'model_config' and 'model' must both be dicts")
    version = moge_version(path, config, state)
    return version, checked_model_config(path, version, config), state


def load_monocular(path, device: str | torch.device = "cpu", model_kwargs: dict | None = None) -> MoGeV1 | MoGeV2:
    """Load MoGe v1 or v2 from a released ``model.pt`` or from our ``.safetensors`` format."""
    path = resolve_checkpoint(path)
    if path.is_file() and _starts_with(path, b"PK"):
        version, config, state = read_moge_pt(path)
    else:
        kind, info, state = read_ours(path)
        if kind != "monocular":
            raise CheckpointError(path, f"this file holds a {kind!r} model, not a monocular network")
        if not isinstance(info, dict):
            raise CheckpointError(path, "malformed monocular header: expected {version, model_config}")
        version = info.get("version")
        config = checked_model_config(path, version, info.get("model_config"))
    config.update(model_kwargs or {})
    return build_monocular(path, version, config, state).to(device)


def save_monocular(model: MoGeV1 | MoGeV2, path) -> Path:
    return save_ours(path, model, "monocular", {"version": model.version, "model_config": model.config})


def _starts_with(path: Path, magic: bytes) -> bool:
    with open(path, "rb") as f:
        return f.read(len(magic)) == magic
