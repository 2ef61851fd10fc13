"""Cross-view completion networks (:class:`~mono3r.models.croco.CroCoNet`) in our format:
``mono3r train --stage croco`` writes them, ``--stage pairwise --init`` starts from them
(:func:`pairwise_from_croco`)."""

from __future__ import annotations

from pathlib import Path

import torch

from ..models.croco import CroCoNet
from ..models.pairwise import PairwiseNet
from .dust3r import config_from_kwargs, fill_dec_blocks2
from .errors import CheckpointError
from .state_dict import load_strict, ours_kind, read_ours, save_ours

CROCO_KIND = "croco"


def save_croco(net: CroCoNet, path) -> Path:
    """Write our format (safetensors + JSON config of the network, atomically)."""
    return save_ours(path, net, CROCO_KIND, net.cfg.to_dict())


def load_croco(path) -> CroCoNet:
    """A CroCo network from our format (its config checked, its tensors loaded strictly)."""
    kind, config, state = read_ours(path)
    if kind != CROCO_KIND:
        raise CheckpointError(path, f"this file holds a {kind!r} model, not a cross-view completion (croco) network")
    with torch.device("meta"):
        net = CroCoNet(config_from_kwargs(path, config))
    return load_strict(path, net, state).eval()


def pairwise_from_croco(croco: CroCoNet) -> PairwiseNet:
    """A DUSt3R network that starts from ``croco``: encoder, ``decoder_embed``, ``dec_norm``,
    ``mask_token`` and both decoders (the second a copy of the first, :func:`fill_dec_blocks2`,
    as DUSt3R starts) from it; the heads at their random initialisation (torch's generator)."""
    net = PairwiseNet(croco.cfg)
    state = fill_dec_blocks2({k: v for k, v in croco.state_dict().items() if not k.startswith("prediction_head.")})
    missing, unexpected = net.load_state_dict(state, strict=False)
    if unexpected or any(not k.startswith("downstream_head") for k in missing):
        raise RuntimeError(f"CroCo -> DUSt3R mismatch: missing {missing[:4]}, unexpected {unexpected[:4]}")
    return net


def is_croco(path) -> bool:
    """Whether ``path`` is our format holding a CroCo network (no tensor is read)."""
    try:
        return ours_kind(path) == CROCO_KIND
    except (CheckpointError, OSError, ValueError):
        return False
