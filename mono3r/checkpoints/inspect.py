"""``mono3r info``: describe any checkpoint file we can read."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import torch

from ..models.monocular import MoGeV1, MoGeV2
from ..models.pairwise import PairwiseNet
from .dust3r import config_from_kwargs, detect_format, read_hf_folder, read_official_pth
from .errors import CheckpointError, safe_torch_load
from .moge import checked_model_config, read_moge_pt
from .registry import resolve_checkpoint
from .state_dict import NO_TENSORS, ours_recipe, read_ours
from .validate import excerpt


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


def _on_meta(build):
    """The module ``build()`` makes, on the meta device: its shapes and parameter count, no weights."""
    with torch.device("meta"):
        return build()


def inspect_checkpoint(path) -> CheckpointInfo:
    """Describe a checkpoint from its configuration and tensor shapes alone: safetensors headers,
    ``config.json``, the pickled dict of a torch file (its tensors memory-mapped, not read)."""
    path = resolve_checkpoint(path)
    fmt = detect_format(path)
    if fmt == "hf":
        cfg, _ = read_hf_folder(path, header_only=True)
        return _describe_pairwise(
            "Hugging Face folder (config.json + model.safetensors)", _on_meta(lambda: PairwiseNet(cfg))
        )
    if fmt == "pth":
        ckpt = safe_torch_load(path)
        if "model_config" in ckpt:
            version, config, _ = read_moge_pt(path, ckpt)
            cls = MoGeV1 if version == 1 else MoGeV2
            return _describe_monocular("MoGe model.pt (torch zip, weights_only)", _on_meta(lambda: cls(**config)))
        cfg, _ = read_official_pth(path, ckpt)
        return _describe_pairwise("official DUSt3R .pth (torch zip, weights_only)", _on_meta(lambda: PairwiseNet(cfg)))
    info = _describe_ours(path)
    recipe = ours_recipe(path)
    if recipe:
        for k, v in recipe.items():
            info.details[f"recipe: {k}"] = v if isinstance(v, str) else json.dumps(v)
    return info


def _describe_ours(path) -> CheckpointInfo:
    kind, config, _ = read_ours(path, prefix=NO_TENSORS)
    fmt_name = f"mono3r safetensors + JSON config ({kind})"
    if kind == "pairwise":
        cfg = config_from_kwargs(path, config)
        return _describe_pairwise(fmt_name, _on_meta(lambda: PairwiseNet(cfg)))
    if kind == "croco":
        from ..models.croco import CroCoNet

        cfg = config_from_kwargs(path, config)
        net = _on_meta(lambda: CroCoNet(cfg))
        arch = (
            f"CroCo (cross-view completion): ViT encoder {cfg.enc_embed_dim}x{cfg.enc_depth} ({cfg.enc_num_heads} "
            f"heads), decoder {cfg.dec_embed_dim}x{cfg.dec_depth} ({cfg.dec_num_heads} heads), patch "
            f"{cfg.patch_size}, {cfg.pos_embed}"
        )
        details = {"use": "pretraining: start a pairwise run from it (mono3r train --stage pairwise --init FILE)"}
        return CheckpointInfo(fmt_name, "cross-view completion (CroCo)", arch, net.num_parameters(), details)
    if kind == "monocular":
        if not isinstance(config, dict):
            raise CheckpointError(path, "malformed monocular header: expected {version, model_config}")
        version = config.get("version")
        mono_cfg = checked_model_config(path, version, config.get("model_config"))
        cls = MoGeV1 if version == 1 else MoGeV2
        return _describe_monocular(fmt_name, _on_meta(lambda: cls(**mono_cfg)))
    if kind == "mono3r":
        from ..models.refine import Refiner
        from .mono3r import mono3r_configs

        pcfg, (mono_cls, mono_cfg), rcfg = mono3r_configs(path, config)
        pairwise = _on_meta(lambda: PairwiseNet(pcfg))
        monocular = _on_meta(lambda: mono_cls(**mono_cfg))
        refiner = _on_meta(lambda: Refiner(rcfg))
        pw = _describe_pairwise(fmt_name, pairwise)
        mono = _describe_monocular(fmt_name, monocular)
        n_ref = sum(p.numel() for p in refiner.parameters())
        details = {
            "pairwise": pw.architecture,
            "monocular": mono.architecture,
            "refiner": f"ConvGRU hidden {rcfg.mono_dim}, cond {rcfg.cond_dim}, stride {rcfg.stride}, {rcfg.iters} "
            f"iterations, anchor {rcfg.anchor} ({n_ref:,} parameters)",
        }
        n = pw.num_parameters + mono.num_parameters + n_ref
        return CheckpointInfo(fmt_name, "Mono3R (pairwise + monocular + refiner)", "Mono3R", n, details)
    if kind == "mono-fusion":
        from ..models.fusion import VARIANT_NAMES, MonoFusionNet
        from .mono3r import fusion_configs

        pcfg, (mono_cls, mono_cfg), fusion = fusion_configs(path, config)
        net = _on_meta(lambda: MonoFusionNet(pcfg, mono_cls(**mono_cfg), fusion))
        pw = _describe_pairwise(fmt_name, net)
        mono = _describe_monocular(fmt_name, net.monocular)
        details = {"pairwise": pw.architecture, "monocular": mono.architecture, "fusion": VARIANT_NAMES[fusion]}
        n = sum(p.numel() for p in net.parameters())
        return CheckpointInfo(fmt_name, f"ablation {VARIANT_NAMES[fusion]}", "Mono3R ablation variant", n, details)
    raise CheckpointError(path, f"unknown model kind {excerpt(kind)} in mono3r metadata")
