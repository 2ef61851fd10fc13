"""``mono3r info``: describe any checkpoint file we can read."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

from .dust3r import build_pairwise, config_from_kwargs, detect_format, read_hf_folder, read_official_pth
from .errors import CheckpointError, safe_torch_load
from .moge import build_monocular, checked_model_config, read_moge_pt
from .registry import resolve_checkpoint
from .state_dict import ours_recipe, read_ours


@dataclass
class CheckpointInfo:
    format: str
    kind: str
    architecture: str
    num_parameters: int
    details: dict = field(default_factory=dict)


def _describe_pairwise(fmt: str, net) -> CheckpointInfo:
    c = net.cfg
    arch = (
        f"DUSt3R: ViT encoder {c.enc_embed_dim}x{c.enc_depth} ({c.enc_num_heads} heads), "
        f"decoder {c.dec_embed_dim}x{c.dec_depth} ({c.dec_num_heads} heads), {c.head_type} head, "
        f"patch {c.patch_size}, {c.pos_embed}"
    )
    details = {"img_size": f"{c.img_size[0]}x{c.img_size[1]}"}
    if c.head_type == "dpt":
        details["dpt widths"] = f"feature {c.dpt_feature_dim}, last {c.dpt_last_dim}, layers {list(c.dpt_layer_dims)}"
    return CheckpointInfo(fmt, "pairwise (DUSt3R)", arch, net.num_parameters(), details)


def _describe_monocular(fmt: str, model) -> CheckpointInfo:
    bb = model.backbone if model.version == 1 else model.encoder.backbone
    b = bb.cfg
    arch = f"MoGe v{model.version}: DINOv2 {b.embed_dim}x{b.depth} ({b.num_heads} heads, patch {b.patch_size})"
    details = {"num_tokens_range": list(model.num_tokens_range)}
    if model.version == 2:
        details["heads"] = ", ".join(
            h for h in ("points_head", "mask_head", "normal_head", "scale_head") if hasattr(model, h)
        )
    return CheckpointInfo(fmt, "monocular (MoGe)", arch, sum(p.numel() for p in model.parameters()), details)


def inspect_checkpoint(path) -> CheckpointInfo:
    path = resolve_checkpoint(path)
    fmt = detect_format(path)
    if fmt == "hf":
        cfg, state = read_hf_folder(path)
        return _describe_pairwise(
            "Hugging Face folder (config.json + model.safetensors)", build_pairwise(path, cfg, state)
        )
    if fmt == "pth":
        ckpt = safe_torch_load(path)
        if "model_config" in ckpt:
            version, config, state = read_moge_pt(path, ckpt)
            return _describe_monocular(
                "MoGe model.pt (torch zip, weights_only)", build_monocular(path, version, config, state)
            )
        cfg, state = read_official_pth(path, ckpt)
        return _describe_pairwise("official DUSt3R .pth (torch zip, weights_only)", build_pairwise(path, cfg, state))
    info = _describe_ours(path)
    recipe = ours_recipe(path)
    if recipe:
        for k, v in recipe.items():
            info.details[f"recipe: {k}"] = v if isinstance(v, str) else json.dumps(v)
    return info


def _describe_ours(path) -> CheckpointInfo:
    kind, config, state = read_ours(path)
    fmt_name = f"mono3r safetensors + JSON config ({kind})"
    if kind == "pairwise":
        return _describe_pairwise(fmt_name, build_pairwise(path, config_from_kwargs(path, config), state))
    if kind == "monocular":
        if not isinstance(config, dict):
            raise CheckpointError(path, "malformed monocular header: expected {version, model_config}")
        version = config.get("version")
        mono_cfg = checked_model_config(path, version, config.get("model_config"))
        return _describe_monocular(fmt_name, build_monocular(path, version, mono_cfg, state))
    if kind == "mono3r":
        from .mono3r import load_mono3r

        model = load_mono3r(path)
        pw = _describe_pairwise(fmt_name, model.pairwise)
        mono = _describe_monocular(fmt_name, model.monocular)
        r = model.refiner.cfg
        details = {
            "pairwise": pw.architecture,
            "monocular": mono.architecture,
            "refiner": f"ConvGRU hidden {r.mono_dim}, cond {r.cond_dim}, stride {r.stride}, {r.iters} iterations "
            f"({sum(p.numel() for p in model.refiner.parameters()):,} parameters)",
        }
        return CheckpointInfo(
            fmt_name,
            "Mono3R (pairwise + monocular + refiner)",
            "Mono3R",
            sum(p.numel() for p in model.parameters()),
            details,
        )
    raise CheckpointError(path, f"unknown model kind {kind!r} in mono3r metadata")
