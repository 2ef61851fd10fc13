"""Cross-view completion networks (:class:`~mono3r.models.croco.CroCoNet`) in our format:
``mono3r train --stage croco`` writes them, ``--stage pairwise --init`` starts from them."""

from __future__ import annotations

from pathlib import Path

import torch

from ..models.croco import CroCoNet
from .dust3r import config_from_kwargs
from .errors import CheckpointError
from .state_dict import load_strict, ours_kind, read_ours, save_ours

CROCO_KIND = "croco"


def save_croco(net: CroCoNet, path) -> Path:
    """Write our format (safetensors + JSON config of the network, atomically)."""
    return save_ours(path, net, CROCO_KIND, net.cfg.to_dict())


def croco_from_tensors(path, config: dict, state: dict[str, torch.Tensor]) -> CroCoNet:
    """A :class:`CroCoNet` of the (checked) pairwise-style ``config`` with ``state`` loaded
    strictly; errors name ``path``."""
    with torch.device("meta"):
        net = CroCoNet(config_from_kwargs(path, config))
    return load_strict(path, net, state).eval()


def load_croco(path) -> CroCoNet:
    """A CroCo network from our format."""
    kind, config, state = read_ours(path)
    if kind != CROCO_KIND:
        raise CheckpointError(path, f"this file holds a {kind!r} model, not a cross-view completion (croco) network")
    return croco_from_tensors(path, config, state)


def is_croco(path) -> bool:
    """Whether ``path`` is our format holding a CroCo network (no tensor is read)."""
    try:
        return ours_kind(path) == CROCO_KIND
    except (CheckpointError, OSError, ValueError):
        return False
