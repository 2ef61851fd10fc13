"""Mono3R = pairwise branch (DUSt3R) + frozen monocular branch (MoGe) + mono-guided refinement.

Per image (once, cached in multi-view runs): the pairwise encoder tokens and the monocular
prediction ``M̂_i`` (invalid pixels set to zero, as the paper does), its validity mask and the
64-channel feature ``F̂_i`` at image resolution. Per pair: decoder + DPT head give ``P^0_i``,
``w_i``, ``F_i``; a confidence-weighted Umeyama fit (weights ``w_i * mask_i``) aligns ``M̂_i`` to
``P^0_i`` (view 2's in view 1's frame); the refiner produces ``P^1 .. P^N``.

Images are ``(B, 3, H, W)`` in ``[-1, 1]``; the monocular branch sees ``(img + 1) / 2`` at
``ceil(H * W / 196)`` tokens (a 16x16 grid at 224x224, no resize).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn

from ..geometry.sim3 import Sim3, umeyama
from .monocular import MoGeV1, MoGeV2, feature_to_image
from .pairwise import PairwiseEncoding, PairwiseNet
from .refine import Refiner, RefinerConfig

# Trained in the paper: the last two decoder blocks of each view and the heads (plus the refiner).
TRAINED_DECODER_BLOCKS = 2


@dataclass
class MonoPrediction:
    """Monocular branch result for a batch of images, at image resolution."""

    points: torch.Tensor  # (B, H, W, 3), zero where invalid
    valid: torch.Tensor  # (B, H, W) bool
    feature: torch.Tensor  # (B, C_mono, H, W), zero where invalid

    def __getitem__(self, idx) -> MonoPrediction:
        return MonoPrediction(self.points[idx], self.valid[idx], self.feature[idx])

    @staticmethod
    def cat(items: list[MonoPrediction]) -> MonoPrediction:
        return MonoPrediction(*(torch.cat([getattr(m, k) for m in items]) for k in ("points", "valid", "feature")))


@dataclass
class ImageCache:
    """Everything per image that pairs reuse: ``image (B,3,H,W)``, pairwise encoding, mono result."""

    image: torch.Tensor
    encoding: PairwiseEncoding
    mono: MonoPrediction

    def __getitem__(self, idx) -> ImageCache:
        return ImageCache(self.image[idx], self.encoding[idx], self.mono[idx])

    @staticmethod
    def cat(items: list[ImageCache]) -> ImageCache:
        return ImageCache(
            torch.cat([c.image for c in items]),
            PairwiseEncoding.cat([c.encoding for c in items]),
            MonoPrediction.cat([c.mono for c in items]),
        )


@dataclass
class Mono3ROutput:
    pts1: torch.Tensor  # (B, H, W, 3) final, view 1's frame
    pts2: torch.Tensor
    conf1: torch.Tensor  # (B, H, W) pairwise confidence w^0
    conf2: torch.Tensor
    iterates: list[tuple[torch.Tensor, torch.Tensor]]  # P^0 .. P^N
    mono1: torch.Tensor  # aligned monocular pointmaps M_i (B, H, W, 3)
    mono2: torch.Tensor
    sim3_1: Sim3
    sim3_2: Sim3
    mask1: torch.Tensor  # monocular validity (B, H, W) bool
    mask2: torch.Tensor
    extra: dict = field(default_factory=dict)


def mono_num_tokens(h: int, w: int) -> int:
    return math.ceil(h * w / 196)


class Mono3R(nn.Module):
    def __init__(self, pairwise: PairwiseNet, monocular: MoGeV1 | MoGeV2, refiner: Refiner | None = None):
        super().__init__()
        self.check_pairwise(pairwise)
        self.pairwise = pairwise
        self.monocular = monocular.eval().requires_grad_(False)
        mono_dim = self.mono_feature_dim(monocular)
        self.refiner = refiner or Refiner(RefinerConfig(pair_dim=pairwise.cfg.dpt_last_dim, mono_dim=mono_dim))
        self.check_refiner(self.refiner, pairwise, mono_dim)

    @staticmethod
    def check_pairwise(pairwise: PairwiseNet) -> None:
        if pairwise.cfg.head_type != "dpt":
            raise ValueError("Mono3R needs a DPT-head pairwise network (the linear head has no feature map F_i)")

    @staticmethod
    def check_refiner(refiner: Refiner, pairwise: PairwiseNet, mono_dim: int, source: str = "") -> None:
        """``source``: where the refiner came from (a file name), for the error message."""
        if refiner.cfg.pair_dim != pairwise.cfg.dpt_last_dim or refiner.cfg.mono_dim != mono_dim:
            raise ValueError(
                f"{source + ': ' if source else ''}refiner widths do not match the branches' feature widths"
            )

    @staticmethod
    def mono_feature_dim(m) -> int:
        """Channels of the monocular feature tap (v1: last upsampling stage; v2: neck level 3)."""
        if m.version == 1:
            return m.head.upsample_blocks[-1][0][1].out_channels
        return m.neck.resamplers[m.feature_level - 1][1].out_channels

    # -------------------------------------------------------------- construction & files
    @classmethod
    def from_checkpoints(cls, pairwise, monocular, device="cpu", **refiner_kwargs) -> Mono3R:
        """DUSt3R checkpoint + MoGe checkpoint, fresh refiner (identity at init)."""
        from ..checkpoints import load_monocular, load_pairwise

        p, m = load_pairwise(pairwise), load_monocular(monocular)
        ref = Refiner(RefinerConfig(pair_dim=p.cfg.dpt_last_dim, mono_dim=cls.mono_feature_dim(m), **refiner_kwargs))
        return cls(p, m, ref).to(device)

    @classmethod
    def pretrained(cls, name: str = "mono3r-mini", device="cpu") -> Mono3R:
        """A shipped model (all parts), in eval mode: ``mono3r-mini`` (default) is trained from
        scratch on synthetic scenes, see ``docs/model_card.md``."""
        from ..checkpoints.registry import SHIPPED, resolve_checkpoint

        if name not in SHIPPED:
            raise ValueError(f"unknown shipped model {name!r}: expected one of {sorted(SHIPPED)}")
        return cls.load(resolve_checkpoint(name), device=device).eval()

    def save(self, path):
        from ..checkpoints.mono3r import save_mono3r

        return save_mono3r(self, path)

    @classmethod
    def load(cls, path, device="cpu") -> Mono3R:
        from ..checkpoints.mono3r import load_mono3r

        return load_mono3r(path).to(device)

    def half_precision_(self, dtype: torch.dtype = torch.bfloat16, heads: bool = False) -> Mono3R:
        """Transformer weights of both branches in ``dtype``; the heads of both branches and the
        refiner stay float32 unless ``heads`` (they are most of the cost once the transformers
        run in half precision)."""
        self.pairwise.half_precision_(dtype, heads=heads)
        self.monocular.half_precision_(dtype, heads=heads)
        if heads:
            self.refiner.half_precision_(dtype)
        return self

    def train(self, mode: bool = True):
        super().train(mode)
        self.monocular.eval()  # frozen branch: never in training mode
        return self

    def set_trainable(self, decoder_blocks: int = TRAINED_DECODER_BLOCKS) -> list[nn.Parameter]:
        """The paper's recipe: freeze everything but the last ``decoder_blocks`` decoder blocks
        of each view (0: none), the two heads and the refiner. Returns the trainable parameters."""
        self.requires_grad_(False)
        p = self.pairwise
        n = len(p.dec_blocks)
        if not 0 <= decoder_blocks <= n:
            raise ValueError(f"decoder_blocks={decoder_blocks}: expected 0..{n} (the decoder has {n} blocks)")
        trainable = [
            *p.dec_blocks[n - decoder_blocks :],
            *p.dec_blocks2[n - decoder_blocks :],
            p.downstream_head1,
            p.downstream_head2,
            self.refiner,
        ]
        if decoder_blocks:
            trainable.append(p.dec_norm)  # normalises the last block's output: trained with it
        for mod in trainable:
            mod.requires_grad_(True)
        for head in (p.downstream_head1, p.downstream_head2):
            # The coarsest fusion block has no skip input: this unit never runs (kept for the keys).
            head.dpt.scratch.refinenet4.resConfUnit1.requires_grad_(False)
        return [q for q in self.parameters() if q.requires_grad]

    # -------------------------------------------------------------- per image
    def monocular_prediction(self, image: torch.Tensor) -> MonoPrediction:
        return monocular_prediction(self.monocular, image)

    def encode_images(self, image: torch.Tensor, true_shape: torch.Tensor | None = None) -> ImageCache:
        return ImageCache(image, self.pairwise.encode(image, true_shape), self.monocular_prediction(image))

    # -------------------------------------------------------------- per pair
    def forward_pair(self, c1: ImageCache, c2: ImageCache, iters: int | None = None) -> Mono3ROutput:
        return decode_and_refine(self.pairwise, self.refiner, c1, c2, iters)

    def forward(
        self, img1: torch.Tensor, img2: torch.Tensor, true_shape1=None, true_shape2=None, iters: int | None = None
    ) -> Mono3ROutput:
        """``img1, img2 (B, 3, H, W)`` in ``[-1, 1]``."""
        if img1.shape == img2.shape:
            both = self.encode_images(
                torch.cat([img1, img2]), None if true_shape1 is None else torch.cat([true_shape1, true_shape2])
            )
            b = img1.shape[0]
            return self.forward_pair(both[:b], both[b:], iters)
        return self.forward_pair(self.encode_images(img1, true_shape1), self.encode_images(img2, true_shape2), iters)


# ------------------------------------------------------------------ the two steps as functions
# (a multi-view run may hold one branch at a time: see mono3r.multiview.inference.StagedModel)
@torch.no_grad()
def monocular_prediction(monocular: MoGeV1 | MoGeV2, image: torch.Tensor) -> MonoPrediction:
    """``image (B, 3, H, W)`` in ``[-1, 1]`` -> the monocular branch's result at image resolution."""
    h, w = image.shape[-2:]
    out = monocular((image.float() + 1) / 2, mono_num_tokens(h, w))
    valid = out.valid  # the monocular outputs are float32 whatever its precision
    points = torch.where(valid[..., None], out.points, torch.zeros_like(out.points))
    feature = feature_to_image(out.feature, (h, w), valid)
    # Channels-last, as the refiner reads it (made once per image, not once per pair).
    return MonoPrediction(points, valid, feature.contiguous(memory_format=torch.channels_last))


def decode_and_refine(
    pairwise: PairwiseNet, refiner: Refiner, c1: ImageCache, c2: ImageCache, iters: int | None = None
) -> Mono3ROutput:
    """Per pair: decoder + DPT heads, Umeyama alignment of each view's monocular pointmap, refinement."""
    out = pairwise.decode(c1.encoding, c2.encoding, feature_dtype=refiner.dtype)
    p1, p2 = out.pts1, out.pts2
    b = p1.shape[0]
    sims, aligned, weights = [], [], []
    for pts, conf, c in ((p1, out.conf1, c1), (p2, out.conf2, c2)):
        wgt = conf.detach() * c.mono.valid.to(conf.dtype)
        sim = umeyama(c.mono.points.reshape(b, -1, 3), pts.detach().reshape(b, -1, 3), wgt.reshape(b, -1))
        m = sim.apply(c.mono.points)
        aligned.append(torch.where(c.mono.valid[..., None], m, torch.zeros_like(m)))
        sims.append(sim)
        weights.append(wgt)
    scale = Refiner.pair_scale(p1.detach(), p2.detach())
    flags = torch.cat([torch.ones(b, dtype=torch.bool), torch.zeros(b, dtype=torch.bool)]).to(p1.device)
    refined = refiner(
        pts=torch.cat([p1, p2]),
        mono=torch.cat(aligned),
        mono_feat=(c1.mono.feature, c2.mono.feature),  # per view: no full-resolution concatenation
        pair_feat=(out.feat1, out.feat2),
        conf=torch.cat([out.conf1, out.conf2]),
        image=torch.cat([c1.image, c2.image]).to(p1.dtype),
        is_ref_view=flags,
        scale=torch.cat([scale, scale]),
        iters=iters,
        anchor_weight=torch.cat(weights),  # sky and other pixels without a monocular point do not count
    )
    iterates = [(p1, p2)] + [(r[:b], r[b:]) for r in refined]
    return Mono3ROutput(
        pts1=iterates[-1][0],
        pts2=iterates[-1][1],
        conf1=out.conf1,
        conf2=out.conf2,
        iterates=iterates,
        mono1=aligned[0],
        mono2=aligned[1],
        sim3_1=sims[0],
        sim3_2=sims[1],
        mask1=c1.mono.valid,
        mask2=c2.mono.valid,
        extra={"feat1": out.feat1, "feat2": out.feat2},
    )
