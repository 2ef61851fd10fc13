"""Our Mono3R checkpoint: one safetensors file with every weight and a JSON config holding the
pairwise config, the monocular version + model_config, and the refiner config. No pickles.

The paper's ablation variants (:class:`~mono3r.models.fusion.MonoFusionNet`) are stored the same
way under the kind ``mono-fusion``: pairwise config, monocular config and ``"fusion"``
(``input`` or ``decoder``) instead of a refiner."""

from __future__ import annotations

from pathlib import Path

import torch

from ..models.fusion import FUSIONS, MonoFusionNet
from ..models.mono3r import Mono3R
from ..models.monocular import MoGeV1, MoGeV2
from ..models.pairwise import PairwiseNet
from ..models.refine import Refiner, RefinerConfig
from .dust3r import config_from_kwargs
from .errors import CheckpointError
from .moge import checked_model_config
from .state_dict import load_strict, read_ours, save_ours
from .validate import REFINER_FIELDS, check_config


def save_mono3r(model: Mono3R, path, recipe: dict | None = None, dtype: torch.dtype | None = None) -> Path:
    config = {
        "pairwise": model.pairwise.cfg.to_dict(),
        "monocular": {"version": model.monocular.version, "model_config": model.monocular.config},
        "refiner": model.refiner.cfg.to_dict(),
    }
    return save_ours(path, model, "mono3r", config, recipe=recipe, dtype=dtype)


PARTS = ("pairwise", "monocular", "refiner")


def _branch_configs(path, config: dict, parts: tuple[str, ...], what: str):
    if not isinstance(config, dict) or not all(isinstance(config.get(p), dict) for p in parts):
        raise CheckpointError(path, f"malformed {what} config: expected objects {', '.join(map(repr, parts))}")
    pcfg = config_from_kwargs(path, config["pairwise"], what="pairwise config")
    mono = config["monocular"]
    version = mono.get("version")
    mono_cfg = checked_model_config(path, version, mono.get("model_config"))
    return pcfg, (MoGeV1 if version == 1 else MoGeV2, mono_cfg)


def mono3r_configs(path, config: dict):
    """The checked pairwise config, ``(MoGe class, model_config)`` and refiner config of a Mono3R header."""
    pcfg, mono = _branch_configs(path, config, PARTS, "Mono3R")
    check_config(path, config["refiner"], REFINER_FIELDS, "refiner config")
    return pcfg, mono, RefinerConfig(**config["refiner"])


FUSION_KIND = "mono-fusion"


def fusion_configs(path, config: dict):
    """The checked pairwise config, ``(MoGe class, model_config)`` and fusion of a ``mono-fusion`` header."""
    pcfg, mono = _branch_configs(path, config, ("pairwise", "monocular"), "mono-fusion")
    fusion = config.get("fusion")
    if fusion not in FUSIONS:
        raise CheckpointError(path, f"fusion {fusion!r}: expected one of {FUSIONS}")
    return pcfg, mono, fusion


def save_fusion(model: MonoFusionNet, path, recipe: dict | None = None, dtype: torch.dtype | None = None) -> Path:
    config = {
        "pairwise": model.cfg.to_dict(),
        "monocular": {"version": model.monocular.version, "model_config": model.monocular.config},
        "fusion": model.fusion,
    }
    return save_ours(path, model, FUSION_KIND, config, recipe=recipe, dtype=dtype)


def load_fusion(path) -> MonoFusionNet:
    kind, config, state = read_ours(path)
    if kind != FUSION_KIND:
        raise CheckpointError(path, f"this file holds a {kind!r} model, not a {FUSION_KIND!r} ablation variant")
    pcfg, (mono_cls, mono_cfg), fusion = fusion_configs(path, config)
    with torch.device("meta"):
        model = MonoFusionNet(pcfg, mono_cls(**mono_cfg), fusion)
    load_strict(path, model, state)
    model.monocular.requires_grad_(False)
    return model.eval()


def load_mono3r_part(path, part: str) -> PairwiseNet | MoGeV1 | MoGeV2 | Refiner:
    """One branch of a Mono3R checkpoint (``part`` in :data:`PARTS`), reading only its tensors."""
    if part not in PARTS:
        raise ValueError(f"part {part!r}: expected one of {PARTS}")
    kind, config, state = read_ours(path, prefix=part + ".")
    if kind != "mono3r":
        raise CheckpointError(path, f"this file holds a {kind!r} model, not Mono3R")
    pcfg, (mono_cls, mono_cfg), rcfg = mono3r_configs(path, config)
    with torch.device("meta"):
        module = {
            "pairwise": lambda: PairwiseNet(pcfg),
            "monocular": lambda: mono_cls(**mono_cfg),
            "refiner": lambda: Refiner(rcfg),
        }[part]()
    load_strict(path, module, state)
    if part == "monocular":
        module.requires_grad_(False)
    return module.eval()


def load_mono3r(path) -> Mono3R:
    kind, config, state = read_ours(path)
    if kind != "mono3r":
        raise CheckpointError(path, f"this file holds a {kind!r} model, not Mono3R")
    pcfg, (mono_cls, mono_cfg), rcfg = mono3r_configs(path, config)
    with torch.device("meta"):
        model = Mono3R(PairwiseNet(pcfg), mono_cls(**mono_cfg), Refiner(rcfg))
    load_strict(path, model, state)
    model.monocular.requires_grad_(False)
    return model.eval()
