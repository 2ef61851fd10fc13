"""``mono3r info``: describe any checkpoint file we can read."""

from __future__ import annotations

from dataclasses import dataclass, field

from .dust3r import detect_format, load_pairwise


@dataclass
class CheckpointInfo:
    format: str
    kind: str
    architecture: str
    num_parameters: int
    details: dict = field(default_factory=dict)


FORMAT_NAMES = {
    "pth": "official DUSt3R .pth (torch zip, weights_only)",
    "hf": "Hugging Face folder (config.json + model.safetensors)",
    "ours": "mono3r safetensors + JSON config",
}


def inspect_checkpoint(path) -> CheckpointInfo:
    fmt = detect_format(path)
    net = load_pairwise(path)
    c = net.cfg
    arch = (
        f"DUSt3R: ViT encoder {c.enc_embed_dim}x{c.enc_depth} ({c.enc_num_heads} heads), "
        f"decoder {c.dec_embed_dim}x{c.dec_depth} ({c.dec_num_heads} heads), {c.head_type} head, "
        f"patch {c.patch_size}, {c.pos_embed}"
    )
    details = {"img_size": f"{c.img_size[0]}x{c.img_size[1]}"}
    if c.head_type == "dpt":
        details["dpt widths"] = f"feature {c.dpt_feature_dim}, last {c.dpt_last_dim}, layers {list(c.dpt_layer_dims)}"
    return CheckpointInfo(FORMAT_NAMES[fmt], "pairwise", arch, net.num_parameters(), details)
