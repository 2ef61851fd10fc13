"""The three training stages of Mono3R-mini, each a model, its trainable parameters and its loss.

- ``pairwise``: a DUSt3R-architecture :class:`~mono3r.models.PairwiseNet` (DPT head) with
  DUSt3R's confidence-aware loss; from random init (all parameters), or fine-tuning a trained
  one (``init`` given, ``train_decoder_blocks = k``: the last k decoder blocks of each view and
  the heads, which is ``dust3r-mini``'s fair baseline of the ``mono3r`` stage).
- ``croco``: cross-view completion pretraining of the pairwise network's encoder and first
  decoder (:class:`~mono3r.models.croco.CroCoNet`, :func:`~mono3r.train.losses.completion_loss`),
  where upstream DUSt3R's training starts; ``pairwise`` with ``init`` a CroCo run continues it.
- ``monocular``: a MoGe-v1-architecture model with a small DINOv2 backbone and MoGe's objective
  (:func:`~mono3r.train.losses.moge_loss`); view 1 of each pair is a training image.
- ``mono3r``: the paper's stage. Monocular branch frozen; trained: the last ``k`` decoder blocks
  and heads + refiner (``paper``), heads + refiner (``heads-refiner``, the paper's Opt.1) or the
  refiner alone (``refiner``, Opt.2); ``L_pair + L_refine`` over ``N`` refinement iterations.
  With ``fusion`` ``input`` or ``decoder`` it trains the paper's Variant 1 or 2 instead
  (:class:`~mono3r.models.fusion.MonoFusionNet`, ``L_pair``; no refiner).

Batches are ``(view1, view2)`` dicts from :class:`~mono3r.data.ViewPairDataset`.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, fields

import numpy as np
import torch
from torch import nn

from ..data.turned import random_turns, turn_views
from ..geometry.correspondences import patch_correspondences
from ..geometry.pointmaps import depth_to_points, mirror_points
from ..models import Mono3R, PairwiseNet, Refiner, RefinerConfig
from ..models.croco import CroCoNet, patchify, random_masks
from ..models.fusion import FUSIONS, MonoFusionNet
from ..models.monocular import MoGeV1
from ..models.pairwise import PairwiseConfig, cross_attention_scores
from .losses import attention_match_loss, completion_loss, moge_loss, mono3r_loss, pair_loss, refine_loss

# Mono3R-mini's architectures (sized for a 2-core CPU; see docs/model_card.md).
MINI_PAIRWISE = PairwiseConfig(
    img_size=(224, 224),
    patch_size=16,
    enc_embed_dim=192,
    enc_depth=6,
    enc_num_heads=3,
    dec_embed_dim=192,
    dec_depth=4,
    dec_num_heads=3,
    head_type="dpt",
    depth_mode=("exp", -math.inf, math.inf),
    conf_mode=("exp", 1, math.inf),
    dpt_feature_dim=48,
    dpt_last_dim=32,
    dpt_layer_dims=(32, 48, 96, 192),
)
MINI_MONOCULAR = dict(
    encoder="dinov2_vitmini14",
    intermediate_layers=4,
    dim_proj=128,
    dim_upsample=[96, 64, 32],
    dim_times_res_block_hidden=1,
    num_res_blocks=1,
    remap_output="exp",
    res_block_norm="group_norm",
    num_tokens_range=[256, 256],
    last_res_blocks=0,
    last_conv_channels=16,
    last_conv_size=1,
)
TRAINABLE = ("paper", "heads-refiner", "refiner")
STAGES = ("croco", "pairwise", "monocular", "mono3r")
# keep each augmentation's draws apart from the others' (seed, step) streams
_TOKENS_STREAM, _FLIP_STREAM, _MASK_STREAM, _TURN_STREAM = 14, 15, 16, 17


def stage_weights(path, kind: str) -> nn.Module:
    """A trained ``kind`` (``"pairwise"`` or ``"monocular"``) network from ``path``: a checkpoint
    in any format its reader takes, or the weights of a training state (``OUT/state.safetensors``
    of a run of that stage: the architecture its header records, else the mini one; its
    optimizer and position are ignored)."""
    from ..checkpoints import load_monocular, load_pairwise
    from ..checkpoints.croco import is_croco, load_croco, pairwise_from_croco
    from .state import is_train_state, load_state_weights, state_model_config

    if kind not in ("pairwise", "monocular"):
        raise ValueError(f"kind {kind!r}: expected 'pairwise' or 'monocular'")
    if not is_train_state(path):
        if kind == "pairwise" and is_croco(path):  # pretraining: its encoder and decoder, new heads
            return pairwise_from_croco(load_croco(path))
        return load_pairwise(path) if kind == "pairwise" else load_monocular(path)
    if kind == "pairwise":
        config = state_model_config(path)
        if config is not None and config.get("kind") == "croco":
            return pairwise_from_croco(croco_state_weights(path, config))
        model = PairwiseNet(MINI_PAIRWISE)
    else:  # monocular states record their config (a grown backbone); older ones are all mini
        model = MoGeV1(**(state_model_config(path) or MINI_MONOCULAR))
    return load_state_weights(path, model)


def croco_state_weights(path, config: dict | None = None) -> CroCoNet:
    """The :class:`CroCoNet` of a ``croco`` run's training state (``config``: its recorded model
    config, read from ``path`` when not given)."""
    from ..checkpoints.dust3r import config_from_kwargs
    from ..checkpoints.errors import CheckpointError
    from .state import load_state_weights, state_model_config

    config = state_model_config(path) if config is None else config
    if config is None or config.get("kind") != "croco":
        raise CheckpointError(path, "not the training state of a croco run")
    croco = CroCoNet(config_from_kwargs(path, {k: v for k, v in config.items() if k != "kind"}))
    return load_state_weights(path, croco)


def gt_in_view1_frame(view1: dict, view2: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Both views' world points ``(B, H, W, 3)`` expressed in view 1's camera frame."""
    w2c = torch.linalg.inv(view1["camera_pose"].double())
    out = []
    for v in (view1, view2):
        p = v["pts3d"].double()
        out.append((p @ w2c[:, None, :3, :3].transpose(-1, -2) + w2c[:, None, None, :3, 3]).float())
    return out[0], out[1]


def view_correspondences(a: dict, b: dict, patch: int) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`~mono3r.geometry.patch_correspondences` of view batch ``a``'s tokens in view batch
    ``b``, both dicts in the training batches' layout (``pts3d`` world points, ``valid_mask``,
    ``camera_pose`` cam2world, ``camera_intrinsics``, ``depthmap``); computed in float64."""
    return patch_correspondences(
        a["pts3d"].double(),
        a["valid_mask"],
        torch.linalg.inv(b["camera_pose"].double()),
        b["camera_intrinsics"].double(),
        b["depthmap"].double(),
        b["valid_mask"],
        patch,
    )


def decoder_blocks_and_heads(net: PairwiseNet, k: int) -> list[nn.Module]:
    """The last ``k`` decoder blocks of each view (``k = 0``: none), the decoder norm and both
    heads: what the paper fine-tunes of the pairwise branch."""
    n = len(net.dec_blocks)
    if not 0 <= k <= n:
        raise ValueError(f"train_decoder_blocks={k}: expected 0..{n} (this decoder has {n} blocks)")
    mods = [*net.dec_blocks[n - k :], *net.dec_blocks2[n - k :], net.downstream_head1, net.downstream_head2]
    if k > 0:
        mods.append(net.dec_norm)  # the norm after the last block: trained with it
    return mods


def param_groups(
    model: nn.Module, weight_decay: float, fresh_lr_mult: float = 1.0, fresh: tuple[str, ...] = ("refiner.",)
) -> list[dict]:
    """Trainable parameters in groups: with weight decay, and without it for norms, biases,
    tokens and position tables (1-D tensors and the named embeddings); with
    ``fresh_lr_mult != 1`` the parameters whose names start with one of ``fresh`` (trained from
    scratch while the rest is fine-tuned: the refiner, a grown backbone's new blocks) form their
    own two groups, whose ``lr_mult`` scales the schedule's learning rate."""
    groups: dict[tuple[bool, bool], list] = {}
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        skip = p.ndim <= 1 or any(s in name for s in ("token", "pos_embed", "position"))
        own = fresh_lr_mult != 1.0 and name.startswith(fresh)
        groups.setdefault((own, skip), []).append(p)
    out = []
    for own in (False, True):
        if own and not any(k[0] for k in groups):
            continue
        for skip in (False, True):
            out.append(
                {
                    "params": groups.get((own, skip), []),
                    "weight_decay": 0.0 if skip else weight_decay,
                    "lr_mult": fresh_lr_mult if own else 1.0,
                }
            )
    return out


@dataclass
class StageSpec:
    """What defines a stage's model and trainable set (saved with its training state)."""

    stage: str
    train_decoder_blocks: int | None = None  # None: the stage's default
    trainable: str = "paper"
    refine_iters: int = 2
    fusion: str = "refine"  # mono3r stage: the paper's refinement, or one of models.fusion.FUSIONS
    refiner_width: float = 1.0  # mono3r stage: a new refiner's condition / point / head widths x this
    match_weight: float = 0.0  # pairwise stage: weight of the cross-attention correspondence loss
    # mono3r stage: RefinerConfig.anchor ("sim3": updates keep pose and scale); None: the given
    # refiner's own (a new refiner: "none", the paper's)
    refiner_anchor: str | None = None
    local_weight: float = 0.0  # monocular stage: weight of the multi-scale local points loss
    backbone_depth: int | None = None  # monocular stage: grow the backbone to this many blocks (train.grow)
    # monocular stage: each step's token count drawn uniformly from [lo, hi], as MoGe trains (None: the
    # image's own, one token per 14 x 14 pixels)
    num_tokens: list[int] | None = None
    flip_prob: float = 0.0  # monocular stage: each image mirrored left-right with this probability
    mask_ratio: float = 0.9  # croco stage: share of view 1's patches hidden (CroCo's 0.9)
    # pairwise stage: share of pairs whose view 2 is view 1 seen by its camera turned in place
    # (mono3r.data.turned: exact ground truth, no parallax)
    turn_prob: float = 0.0

    # Fields added after the first training states were written: left out of ``to_dict`` while at
    # their default, so those states (which lack them) still match and resume.
    LATER_FIELDS = (
        "fusion",
        "refiner_width",
        "match_weight",
        "refiner_anchor",
        "local_weight",
        "backbone_depth",
        "num_tokens",
        "flip_prob",
        "mask_ratio",
        "turn_prob",
    )

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        defaults = {f.name: f.default for f in fields(self)}
        for name in self.LATER_FIELDS:
            if d[name] == defaults[name]:
                del d[name]
        return d


class Task:
    """A stage's model, trainable parameters, loss and export. ``net`` is what the loss calls:
    the model itself, or its DistributedDataParallel wrapper (set by the training loop)."""

    spec: StageSpec
    model: nn.Module
    net: nn.Module | None = None
    # set by the training loop before each loss: the run's seed and the steps done so far, for
    # draws that must come out the same in a resumed run as in one run straight
    seed: int = 0
    step: int = 0

    def forward(self, *args):
        return (self.net or self.model)(*args)

    def loss(self, v1: dict, v2: dict, device: torch.device) -> tuple[torch.Tensor, dict[str, float]]:
        raise NotImplementedError

    def export(self, path) -> None:
        raise NotImplementedError

    def fresh_prefixes(self) -> tuple[str, ...]:
        """Names (prefixes) of the parameters this task trains from scratch while the rest is
        fine-tuned; ``TrainConfig.fresh_lr_mult`` scales their learning rate."""
        return ("refiner.",)

    def model_config(self) -> dict | None:
        """The architecture a training state records beside its weights, for stages whose model
        is not fixed by the mini config (the monocular stage: a grown backbone, or any MoGe-1
        network given as ``init``); None where the stage's state has always been read as mini."""
        return None

    def kind(self) -> str:
        return self.spec.stage


class PairwiseTask(Task):
    def __init__(self, spec: StageSpec, init: PairwiseNet | None = None):
        self.spec = spec
        self.model = init if init is not None else PairwiseNet(MINI_PAIRWISE)
        k = spec.train_decoder_blocks
        if k is None:
            self.model.requires_grad_(True)
        else:
            self.model.requires_grad_(False)
            for m in decoder_blocks_and_heads(self.model, k):
                m.requires_grad_(True)
        _freeze_unused_dpt_unit(self.model)

    def turned_pairs(self, v1: dict, v2: dict) -> dict:
        """``v2`` with each pair's view 2 replaced, with probability ``spec.turn_prob`` (a draw of
        the run's seed and step, so a resumed run turns the same pairs), by view 1 seen by its
        camera turned in place (:func:`~mono3r.data.turned.turn_views`,
        :func:`~mono3r.data.turned.random_turns`)."""
        rng = np.random.default_rng((self.seed, self.step, _TURN_STREAM))
        b = len(v1["img"])
        pick = rng.random(b) < self.spec.turn_prob
        turns = random_turns(rng, b)
        if not pick.any():
            return v2
        turned = turn_views(v1, turns)
        sel = torch.from_numpy(pick)
        out = {}
        for key, new in turned.items():
            old = v2.get(key)
            if isinstance(new, torch.Tensor) and isinstance(old, torch.Tensor):
                out[key] = torch.where(sel.reshape(-1, *[1] * (new.dim() - 1)), new.to(old.dtype), old)
            elif isinstance(new, (list, tuple)):
                out[key] = [f"{a}/turned" if k else c for a, c, k in zip(new, old, pick)]
            else:  # labels of only one of the two batches: none for the mix
                out[key] = None
        return out

    def loss(self, v1, v2, device):
        if self.spec.turn_prob > 0:
            v2 = self.turned_pairs(v1, v2)
        gt1, gt2 = gt_in_view1_frame(v1, v2)
        matching = self.spec.match_weight > 0
        with cross_attention_scores(self.model) if matching else contextlib.nullcontext([]) as scores:
            out = self.forward(v1["img"].to(device), v2["img"].to(device))
        m1, m2 = v1["valid_mask"].to(device), v2["valid_mask"].to(device)
        loss = pair_loss(out.pts1, out.pts2, out.conf1, out.conf2, gt1.to(device), gt2.to(device), m1, m2)
        parts = {"pair": loss.item()}
        if matching:
            match, acc = self.match_loss(scores, v1, v2, device)
            loss = loss + self.spec.match_weight * match
            parts |= {"match": match.item(), "match_acc": acc.item()}
        return loss, parts

    def match_loss(self, scores, v1, v2, device) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean :func:`~mono3r.train.losses.attention_match_loss` over every decoder block and
        both directions (view 1's queries on view 2's tokens and the reverse), against the
        ground-truth token correspondences of the pair; and the mean peak accuracy."""
        patch = self.model.cfg.patch_size
        corr = [tuple(t.to(device) for t in view_correspondences(a, b, patch)) for a, b in ((v1, v2), (v2, v1))]
        terms = [attention_match_loss(logits, *corr[view]) for view, _, logits in scores]
        return torch.stack([t[0] for t in terms]).mean(), torch.stack([t[1] for t in terms]).mean()

    def export(self, path):
        from ..checkpoints.dust3r import save_pairwise

        save_pairwise(self.model, path)


class CroCoTask(Task):
    """Cross-view completion: view 1 of each pair with ``spec.mask_ratio`` of its patches hidden
    (a draw of the run's seed and step, as :meth:`MonocularTask.step_tokens`), view 2 whole."""

    def __init__(self, spec: StageSpec, init: CroCoNet | None = None):
        if not 0 < spec.mask_ratio < 1:
            raise ValueError(f"mask_ratio={spec.mask_ratio!r}: expected a share of patches in (0, 1)")
        self.spec = spec
        self.model = init if init is not None else CroCoNet(MINI_PAIRWISE)
        self.model.requires_grad_(True)

    def masks(self, batch: int, num_patches: int) -> torch.Tensor:
        seed = int(np.random.default_rng((self.seed, self.step, _MASK_STREAM)).integers(2**62))
        return random_masks(batch, num_patches, self.spec.mask_ratio, torch.Generator().manual_seed(seed))

    def loss(self, v1, v2, device):
        img1, img2 = v1["img"].to(device), v2["img"].to(device)
        target = patchify(img1, self.model.cfg.patch_size)
        masks = self.masks(len(img1), target.shape[1]).to(device)
        loss = completion_loss(self.forward(img1, img2, masks), target, masks)
        return loss, {"completion": loss.item()}

    def model_config(self) -> dict:
        return {"kind": "croco", **self.model.cfg.to_dict()}

    def export(self, path):
        from ..checkpoints.croco import save_croco

        save_croco(self.model, path)


class MonocularTask(Task):
    def __init__(self, spec: StageSpec, init: MoGeV1 | None = None):
        self.spec = spec
        self.model = init if init is not None else MoGeV1(**MINI_MONOCULAR)
        self.new_blocks: list[int] = []
        if spec.backbone_depth is not None:
            from .grow import deepen_monocular, new_block_indices

            self.new_blocks = new_block_indices(len(self.model.backbone.blocks), spec.backbone_depth)
            self.model = deepen_monocular(self.model, spec.backbone_depth)
        self.model.requires_grad_(True)

    def fresh_prefixes(self) -> tuple[str, ...]:
        return tuple(f"backbone.blocks.{i}." for i in self.new_blocks)

    def model_config(self) -> dict:
        return self.model.config

    def mirror(self, img: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor):
        """Mirror each image left-right with probability ``spec.flip_prob`` (a function of the
        run's seed and step, as :meth:`step_tokens`): ``img (B,3,H,W)``, camera-frame ``gt
        (B,H,W,3)`` (:func:`~mono3r.geometry.pointmaps.mirror_points`), ``valid (B,H,W)``. The
        synthetic outdoor scenes are laid out one way round (runs/README.md, "Mirrored images");
        mirrored, they show it both ways round."""
        rng = np.random.default_rng((self.seed, self.step, _FLIP_STREAM))
        flip = torch.from_numpy(rng.random(len(img)) < self.spec.flip_prob).to(img.device)
        if not flip.any():
            return img, gt, valid
        img = torch.where(flip[:, None, None, None], img.flip(-1), img)
        gt = torch.where(flip[:, None, None, None], mirror_points(gt), gt)
        valid = torch.where(flip[:, None, None], valid.flip(-1), valid)
        return img, gt, valid

    def step_tokens(self, hw: tuple[int, int]) -> int:
        """This step's token count: with ``spec.num_tokens = [lo, hi]`` drawn uniformly from it,
        a function of the run's seed and the step alone (so a resumed run draws what a run
        straight would, whatever else uses a generator), the image resized to it
        (``MoGeV1.preprocess``) and the outputs back to the image's size for the loss; otherwise
        the image's own count, one token per 14 x 14 pixels."""
        if self.spec.num_tokens is None:
            return math.ceil(hw[0] * hw[1] / 196)
        lo, hi = self.spec.num_tokens
        return int(np.random.default_rng((self.seed, self.step, _TOKENS_STREAM)).integers(lo, hi + 1))

    def loss(self, v1, v2, device):
        # View 1 of each pair: over an epoch every view appears in that role anyway.
        img = (v1["img"].to(device) + 1) / 2
        depth, K, valid = (v1[k].to(device) for k in ("depthmap", "camera_intrinsics", "valid_mask"))
        gt = depth_to_points(depth, K)
        if self.spec.flip_prob > 0:
            img, gt, valid = self.mirror(img, gt, valid)
        tokens = self.step_tokens(img.shape[-2:])
        out = self.forward(img, tokens)
        res = moge_loss(out.points, out.mask, gt, valid, local_weight=self.spec.local_weight)
        logged = {"points": res.points.item(), "mask": res.mask.item()}
        if self.spec.num_tokens is not None:
            logged["tokens"] = tokens
        if res.local is not None:
            logged["local"] = res.local.item()
        return res.total, logged

    def export(self, path):
        from ..checkpoints.moge import save_monocular

        save_monocular(self.model, path)


class Mono3RTask(Task):
    def __init__(self, spec: StageSpec, pairwise: PairwiseNet, monocular: MoGeV1, refiner: Refiner | None = None):
        self.spec = spec
        mono_dim = Mono3R.mono_feature_dim(monocular)
        if refiner is not None and spec.refiner_width != 1.0:
            raise ValueError("refiner_width (--refiner-width) sizes a new refiner; the given one keeps its own widths")
        if refiner is None:
            w, base = spec.refiner_width, RefinerConfig()
            if not w > 0:
                raise ValueError(f"refiner_width={w!r}: expected a positive multiple of the default widths")
            refiner = Refiner(
                RefinerConfig(
                    pair_dim=pairwise.cfg.dpt_last_dim,
                    mono_dim=mono_dim,
                    iters=spec.refine_iters,
                    # the GRU's hidden width stays the monocular feature width, as the paper has it
                    cond_dim=max(1, round(base.cond_dim * w)),
                    point_dim=max(1, round(base.point_dim * w)),
                    head_dim=max(1, round(base.head_dim * w)),
                )
            )
        refiner.cfg.iters = spec.refine_iters
        if spec.refiner_anchor is not None:
            refiner.cfg.anchor = spec.refiner_anchor
            refiner.cfg.__post_init__()  # the anchor's name is checked
        self.model = Mono3R(pairwise, monocular, refiner)
        if spec.trainable not in TRAINABLE:
            raise ValueError(f"trainable={spec.trainable!r}: expected one of {TRAINABLE}")
        k = 2 if spec.train_decoder_blocks is None else spec.train_decoder_blocks
        if spec.trainable == "refiner":  # Opt.2
            self.model.requires_grad_(False)
            self.model.refiner.requires_grad_(True)
        else:  # paper: k blocks + heads + refiner; Opt.1: heads + refiner (k = 0)
            self.model.set_trainable(k if spec.trainable == "paper" else 0)

    def loss(self, v1, v2, device):
        return self.loss_of(self.forward(v1["img"].to(device), v2["img"].to(device)), v1, v2, device)

    def loss_of(self, out, v1, v2, device):
        """The loss and its parts for ``out``, the model's output on the pair ``v1, v2``."""
        gt1, gt2 = gt_in_view1_frame(v1, v2)
        m1, m2 = v1["valid_mask"].to(device), v2["valid_mask"].to(device)
        gt1, gt2 = gt1.to(device), gt2.to(device)
        res = mono3r_loss(out, gt1, gt2, m1, m2)
        with torch.no_grad():
            # The unweighted regression error of P^0 beside each iterate's: refinement pays off
            # where reg_N < reg_0.
            _, (reg0,) = refine_loss(out.iterates[:1], gt1, gt2, m1, m2)
        parts = {"pair": res.pair.item(), "refine": float(res.refine.detach()), "reg_0": float(reg0)}
        parts |= {f"reg_{k + 1}": float(t.detach()) for k, t in enumerate(res.per_iteration)}
        return res.total, parts

    def export(self, path):
        self.model.save(path)


class FusionTask(PairwiseTask):
    """The paper's Variant 1 / 2 (``spec.fusion`` ``input`` / ``decoder``): a
    :class:`~mono3r.models.fusion.MonoFusionNet` built on a trained pairwise network, trained with
    ``L_pair`` on what the paper trains for that variant (see ``trainable_modules``)."""

    def __init__(self, spec: StageSpec, pairwise: PairwiseNet | MonoFusionNet, monocular: MoGeV1 | None = None):
        if spec.fusion not in FUSIONS:
            raise ValueError(f"fusion={spec.fusion!r}: FusionTask trains one of {FUSIONS}")
        if spec.trainable != "paper" or spec.train_decoder_blocks is not None:
            raise ValueError("a variant trains what the paper trains for it: no --trainable / --train-decoder-blocks")
        self.spec = spec
        if isinstance(pairwise, MonoFusionNet):
            if pairwise.fusion != spec.fusion:
                raise ValueError(f"--init holds fusion {pairwise.fusion!r}, not {spec.fusion!r}")
            self.model = pairwise
        else:
            self.model = MonoFusionNet.from_pairwise(pairwise, monocular, spec.fusion)
        self.model.requires_grad_(False)
        for m in self.model.trainable_modules():
            m.requires_grad_(True)
        _freeze_unused_dpt_unit(self.model)

    def export(self, path):  # the loss is PairwiseTask's (L_pair)
        from ..checkpoints.mono3r import save_fusion

        save_fusion(self.model, path)

    def kind(self) -> str:
        return f"mono3r ({self.model.variant_name})"


def _freeze_unused_dpt_unit(net: PairwiseNet) -> None:
    if net.cfg.head_type == "dpt":
        for head in (net.downstream_head1, net.downstream_head2):
            # The coarsest fusion block has no skip input: this unit never runs (kept for the keys).
            head.dpt.scratch.refinenet4.resConfUnit1.requires_grad_(False)
