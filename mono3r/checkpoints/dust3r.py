"""Readers for DUSt3R checkpoints: the official ``.pth``, the Hugging Face folder, and ours.

Deliberate handling of upstream's quirks (never ``strict=False``):
- ``.pth`` files hold ``{'model': state_dict, 'args': Namespace(model="...")}``; the model
  string is parsed, not evaluated. As upstream's ``load_model`` does, a model loaded this way
  always runs with ``landscape_only=False`` and the plain patch embedding.
- CroCo pre-training checkpoints lack ``dec_blocks2``: it is initialised from ``dec_blocks``.
- DPT heads register ``scratch.layer_rn.k`` and ``scratch.layer{k+1}_rn`` for one conv; files
  may carry either name or both (safetensors drops one).
- The DPT widths (``feature_dim``, ``last_dim``, ``layer_dims``) are read off the tensor shapes,
  since neither the model string nor ``config.json`` can express them.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch

from ..models.pairwise import PairwiseConfig, PairwiseNet
from .errors import CheckpointError, safe_torch_load
from .model_string import ModelStringError, parse_model_string
from .registry import resolve_checkpoint
from .state_dict import load_strict, read_ours, read_safetensors, safetensors_meta_state, save_ours
from .validate import PAIRWISE_FIELDS, check_config, excerpt

# kwargs upstream accepts that have no effect on weights or inference.
_IGNORED_KWARGS = {"mask_ratio", "norm_layer"}


def config_from_kwargs(path, kwargs: dict, state: dict | None = None, what: str = "model config") -> PairwiseConfig:
    """A :class:`PairwiseConfig` from untrusted keyword arguments (a model string, ``config.json``
    or our header), every field type- and range-checked first (:data:`PAIRWISE_FIELDS`)."""
    check_config(path, kwargs, PAIRWISE_FIELDS, what)
    norm = {}
    for k, v in kwargs.items():
        if k in _IGNORED_KWARGS:
            continue
        if isinstance(v, list):
            v = tuple(v)
        if k in ("depth_mode", "conf_mode"):
            v = tuple(float(x) if isinstance(x, (int, float)) and math.isinf(x) else x for x in v)
        norm[k] = v
    if state is not None and norm.get("head_type") == "dpt":
        norm.update(dpt_widths_from_state(path, state))
    try:
        return PairwiseConfig(**norm)
    except (TypeError, ValueError) as e:
        raise CheckpointError(path, f"invalid model configuration: {e}") from None


def dpt_widths_from_state(path, state: dict) -> dict:
    p = "downstream_head1.dpt."
    try:
        layer_dims = tuple(int(state[f"{p}act_postprocess.{k}.0.weight"].shape[0]) for k in range(4))
        feature_dim = int(state[f"{p}scratch.refinenet1.out_conv.weight"].shape[0])
        last_dim = int(state[f"{p}head.4.weight"].shape[1])
    except KeyError as e:
        raise CheckpointError(path, f"DPT head weights missing: {e}") from None
    return {"dpt_feature_dim": feature_dim, "dpt_last_dim": last_dim, "dpt_layer_dims": layer_dims}


def fill_dec_blocks2(state: dict) -> dict:
    """``state`` with the second decoder's tensors (``dec_blocks2.*``) copied from the first where it
    has none: a CroCo network's state, from which DUSt3R starts both decoders alike."""
    if any(k.startswith("dec_blocks2.") for k in state):
        return state
    state = dict(state)
    for k in [k for k in state if k.startswith("dec_blocks.")]:
        state["dec_blocks2." + k[len("dec_blocks.") :]] = state[k]
    return state


def build_pairwise(path, cfg: PairwiseConfig, state: dict) -> PairwiseNet:
    with torch.device("meta"):
        net = PairwiseNet(cfg)
    load_strict(path, net, fill_dec_blocks2(state))
    return net.eval()


def read_official_pth(path, ckpt: dict | None = None) -> tuple[PairwiseConfig, dict]:
    ckpt = safe_torch_load(path) if ckpt is None else ckpt
    if "model" not in ckpt or "args" not in ckpt:
        raise CheckpointError(
            path, f"expected keys 'model' and 'args' (official DUSt3R .pth), found {sorted(ckpt)[:8]}"
        )
    model_string = getattr(ckpt["args"], "model", None)
    if not isinstance(model_string, str):
        raise CheckpointError(path, "args.model (the model string) is missing")
    try:
        _, kwargs = parse_model_string(model_string)
    except ModelStringError as e:
        raise CheckpointError(path, str(e)) from None
    kwargs.update(landscape_only=False, patch_embed_cls="PatchEmbedDust3R")
    state = ckpt["model"]
    if not isinstance(state, dict):
        raise CheckpointError(path, f"'model' is a {type(state).__name__}, expected a dict of tensors")
    return config_from_kwargs(path, kwargs, state, "model string"), state


def read_hf_folder(path, header_only: bool = False) -> tuple[PairwiseConfig, dict]:
    """``(config, state)`` of a Hugging Face folder; ``header_only``: the state as meta tensors
    from the safetensors header (enough for the config, no weight is read)."""
    path = Path(path)
    cfg_file, weights = path / "config.json", path / "model.safetensors"
    for f in (cfg_file, weights):
        if not f.is_file():
            raise CheckpointError(path, f"Hugging Face folder lacks {f.name}")
    if cfg_file.stat().st_size > 1_000_000:
        raise CheckpointError(cfg_file, f"{cfg_file.stat().st_size} bytes, expected a config.json under 1 MB")
    try:
        kwargs = json.loads(cfg_file.read_text())  # accepts the Infinity tokens the hub mixin writes
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise CheckpointError(cfg_file, f"invalid JSON: {excerpt(str(e))}") from None
    state = safetensors_meta_state(weights) if header_only else read_safetensors(weights)[0]
    return config_from_kwargs(cfg_file, kwargs, state, "config.json"), state


def detect_format(path) -> str:
    """``'hf'``, ``'pth'``, ``'ours'`` or ``'moge'`` from the path and its contents."""
    path = resolve_checkpoint(path)
    if path.is_dir():
        return "hf"
    if not path.exists():
        raise CheckpointError(path, "no such file or directory")
    with open(path, "rb") as f:
        head = f.read(9)
    size = path.stat().st_size
    # safetensors: an 8-byte little-endian header length, then the JSON header. Tested first: the
    # length's low byte is 0x80 in one file of 256, which a bare pickle test takes for a .pth.
    if len(head) == 9 and head[8:9] == b"{" and 0 < int.from_bytes(head[:8], "little") <= size - 8:
        return "ours"
    if head[:2] == b"PK" or (head[:1] == b"\x80" and head[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05")):
        return "pth"  # a zip (torch.save) or a bare pickle (protocol 2-5)
    raise CheckpointError(path, "unrecognised checkpoint format (expected .pth, a HF folder or .safetensors)")


def load_pairwise(path, device: str | torch.device = "cpu") -> PairwiseNet:
    """Load a DUSt3R network from an official ``.pth``, a HF folder, our ``.safetensors``, a
    shipped name or a Hugging Face repo id / alias (see :mod:`~mono3r.checkpoints.registry`)."""
    path = resolve_checkpoint(path)
    fmt = detect_format(path)
    if fmt == "hf":
        cfg, state = read_hf_folder(path)
    elif fmt == "pth":
        cfg, state = read_official_pth(path)
    else:
        kind, config, state = read_ours(path)
        if kind == "croco":
            raise CheckpointError(
                path,
                "this file holds a cross-view completion (croco) network: pretraining, without pointmap "
                "heads; start a pairwise run from it (mono3r train --stage pairwise --init FILE)",
            )
        if kind != "pairwise":
            raise CheckpointError(path, f"this file holds a {kind!r} model, not a pairwise network")
        cfg = config_from_kwargs(path, config)
    return build_pairwise(path, cfg, state).to(device)


def save_pairwise(net: PairwiseNet, path) -> Path:
    """Write our format (safetensors + JSON config, atomically)."""
    return save_ours(path, net, "pairwise", net.cfg.to_dict())
