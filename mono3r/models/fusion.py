"""The paper's two alternatives to mono-guided refinement (§4.4 "Model variants", rows 2-3 of its
ablation table), built so the ablation can be rerun.

- **Variant 1** (``fusion="input"``): the monocular pointmap is concatenated with the image as a
  6-channel input. The patch embedding takes 6 channels; the 3 new ones start at zero, so the
  network starts as the pairwise one it is built from. Encoder, decoder and heads are trained.
- **Variant 2** (``fusion="decoder"``): the monocular feature ``F̂`` (``(B, C_mono, H, W)``),
  average-pooled to the patch grid, is added to the input tokens of decoder blocks
  ``0, L/3, 2L/3, L-1`` of each view (the paper's 0, 4, 8, 11 of 12) through a LayerNorm +
  Linear whose Linear starts at zero. The encoder is frozen; decoder and heads are trained.

In both the monocular branch is frozen. A :class:`MonoFusionNet` is a
:class:`~mono3r.models.pairwise.PairwiseNet`: its :meth:`~MonoFusionNet.encode` runs the
monocular branch on each image and keeps what the decoder needs, so the multi-view pipeline
runs it as it runs DUSt3R. Images are ``(B, 3, H, W)`` in ``[-1, 1]``.
"""

from __future__ import annotations

import torch
from torch import nn

from .layers import layer_norm
from .mono3r import Mono3R, monocular_prediction
from .monocular import MoGeV1, MoGeV2
from .pairwise import PairwiseConfig, PairwiseEncoding, PairwiseNet, PairwisePatchEmbed

FUSIONS = ("input", "decoder")
VARIANT_NAMES = {"input": "Variant 1 (mono pointmap as input channels)", "decoder": "Variant 2 (decoder fusion)"}


def fusion_blocks(depth: int) -> list[int]:
    """Decoder blocks whose input receives the monocular tokens: ``0, L/3, 2L/3, L-1``."""
    return sorted({0, depth // 3, 2 * depth // 3, depth - 1})


def mono_input_channels(points: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Monocular pointmap ``(B, H, W, 3)`` (zero where ``valid (B, H, W)`` is False) -> ``(B, 3, H, W)``
    divided by each image's median valid depth (the prediction's scale is arbitrary) and clipped
    to ``[-10, 10]``; zero where invalid."""
    z = torch.where(valid, points[..., 2], torch.full_like(points[..., 2], float("nan")))
    med = z.flatten(1).nanmedian(dim=1).values.nan_to_num(1.0).clamp_min(1e-6)
    out = (points / med[:, None, None, None]).clamp(-10, 10) * valid[..., None]
    return out.permute(0, 3, 1, 2)


def pooled_tokens(feature: torch.Tensor, patch: int, transposed: torch.Tensor | None) -> torch.Tensor:
    """``feature (B, C, H, W)`` averaged over each patch -> ``(B, N, C)`` in the encoder's token
    order (row-major; portrait images stored landscape, ``transposed``, in their true orientation)."""
    grid = nn.functional.avg_pool2d(feature.float(), patch)
    if transposed is None:
        return grid.flatten(2).transpose(1, 2)
    out = grid.new_empty(grid.shape[0], grid.shape[2] * grid.shape[3], grid.shape[1])
    out[~transposed] = grid[~transposed].flatten(2).transpose(1, 2)
    out[transposed] = grid[transposed].transpose(-1, -2).flatten(2).transpose(1, 2)
    return out


class TokenFusion(nn.Module):
    """``x + Linear(LayerNorm(m))``: monocular tokens ``m (B, N, C_mono)`` into decoder tokens
    ``x (B, N, C_dec)``. The Linear starts at zero (the network starts as its pairwise one)."""

    def __init__(self, mono_dim: int, dim: int):
        super().__init__()
        self.norm = layer_norm(mono_dim)
        self.proj = nn.Linear(mono_dim, dim)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        return x + self.proj(self.norm(m.to(x.dtype))).to(x.dtype)


class MonoFusionNet(PairwiseNet):
    """A DUSt3R network that sees a frozen monocular branch's output (Variant 1 or 2, above)."""

    def __init__(self, cfg: PairwiseConfig, monocular: MoGeV1 | MoGeV2, fusion: str):
        if fusion not in FUSIONS:
            raise ValueError(f"fusion={fusion!r}: expected one of {FUSIONS}")
        super().__init__(cfg)
        Mono3R.check_pairwise(self)
        self.fusion = fusion
        self.monocular = monocular.eval().requires_grad_(False)
        if fusion == "input":
            self.patch_embed = PairwisePatchEmbed(cfg.patch_size, cfg.enc_embed_dim, in_channels=6)
        else:
            mono_dim = Mono3R.mono_feature_dim(monocular)
            self.fusion_blocks = fusion_blocks(cfg.dec_depth)
            self.fuse1 = nn.ModuleList([TokenFusion(mono_dim, cfg.dec_embed_dim) for _ in self.fusion_blocks])
            self.fuse2 = nn.ModuleList([TokenFusion(mono_dim, cfg.dec_embed_dim) for _ in self.fusion_blocks])

    @classmethod
    def from_pairwise(cls, pairwise: PairwiseNet, monocular: MoGeV1 | MoGeV2, fusion: str) -> MonoFusionNet:
        """Built on a trained pairwise network: its weights copied, the new ones at their start
        (zero input channels / zero fusion projections), so the outputs equal ``pairwise``'s."""
        net = cls(pairwise.cfg, monocular, fusion).to(pairwise.mask_token.device)
        state = dict(pairwise.state_dict())
        if fusion == "input":
            w = state["patch_embed.proj.weight"]
            state["patch_embed.proj.weight"] = torch.cat([w, torch.zeros_like(w)], dim=1)
        missing, unexpected = net.load_state_dict(state, strict=False)
        ours = ("monocular.", "fuse1.", "fuse2.")  # the monocular branch's own, and the new modules
        if unexpected or any(not k.startswith(ours) for k in missing):
            raise ValueError(f"pairwise weights do not fit: missing {missing[:4]}, unexpected {unexpected[:4]}")
        net.monocular.requires_grad_(False)
        return net

    def train(self, mode: bool = True):
        super().train(mode)
        self.monocular.eval()  # frozen branch: never in training mode
        return self

    @property
    def variant_name(self) -> str:
        return VARIANT_NAMES[self.fusion]

    def trainable_modules(self) -> list[nn.Module]:
        """What the paper trains: Variant 1 everything but the monocular branch; Variant 2 the
        decoder, the fusion modules and the heads (encoder frozen)."""
        if self.fusion == "input":
            return [m for name, m in self.named_children() if name != "monocular"]
        return [
            self.decoder_embed,
            self.dec_blocks,
            self.dec_blocks2,
            self.dec_norm,
            self.fuse1,
            self.fuse2,
            self.downstream_head1,
            self.downstream_head2,
        ]

    def encode(self, img: torch.Tensor, true_shape: torch.Tensor | None = None) -> PairwiseEncoding:
        """Monocular branch, then the pairwise encoder: on the 6-channel input (Variant 1), or
        with the pooled monocular feature kept as the encoding's ``side`` tokens (Variant 2)."""
        mono = monocular_prediction(self.monocular, img)
        if self.fusion == "input":
            mono_in = mono_input_channels(mono.points, mono.valid).to(img.dtype)
            return super().encode(torch.cat([img, mono_in], dim=1), true_shape)
        enc = super().encode(img, true_shape)
        enc.side = pooled_tokens(mono.feature, self.cfg.patch_size, enc.transposed)
        return enc

    def decoder_input(self, k, f1, f2, enc1, enc2):
        if self.fusion != "decoder" or k not in self.fusion_blocks:
            return f1, f2
        if enc1.side is None or enc2.side is None:
            raise ValueError("Variant 2 decodes encodings made by its own encode (they carry the monocular tokens)")
        j = self.fusion_blocks.index(k)
        return self.fuse1[j](f1, enc1.side), self.fuse2[j](f2, enc2.side)

    def encoder_modules(self) -> list[nn.Module]:
        return [*super().encoder_modules(), self.monocular]  # no longer needed once images are encoded

    def half_precision_(self, dtype: torch.dtype = torch.bfloat16, heads: bool = False) -> MonoFusionNet:
        super().half_precision_(dtype, heads=heads)
        self.monocular.half_precision_(dtype, heads=heads)
        return self
