"""Cross-view completion (CroCo), the pretraining DUSt3R's network starts from.

Most of one view's patches are hidden; the encoder sees the rest, and a decoder that
cross-attends to the whole second view (another picture of the same scene) predicts the hidden
pixels. Filling in what one view hides from what the other shows needs the two views to be put
in correspondence, which is what the pairwise network later needs for relative pose.

Reads top to bottom: patch embedding -> ViT encoder on view 1's visible tokens and on all of
view 2's -> ``decoder_embed`` -> view 1's tokens back on the full grid (``mask_token`` where
hidden) -> decoder blocks, each attending to view 2's embedded tokens (fixed across blocks) ->
``dec_norm`` -> ``prediction_head``: ``p * p * 3`` pixel values per patch.

The modules are the pairwise network's encoder and first decoder, under the same names
(:class:`~mono3r.models.PairwiseNet`: ``patch_embed``, ``enc_blocks``, ``enc_norm``,
``decoder_embed``, ``dec_blocks``, ``dec_norm``, ``mask_token``), so
:func:`~mono3r.checkpoints.croco.pairwise_from_croco` hands them over; DUSt3R's second decoder
starts as a copy of the first.

Conventions: images ``(B, 3, H, W)`` in ``[-1, 1]``, ``H`` and ``W`` multiples of the patch
size; ``masks (B, N)`` bool, True where view 1's patch is hidden, the same count in every row;
patches in row-major grid order, each flattened as ``(row in patch, col in patch, channel)``.
"""

from __future__ import annotations

import torch
from torch import nn

from .layers import layer_norm, rope_table, weight_dtype
from .pairwise import PairwiseConfig, PairwiseNet, PairwisePatchEmbed, encode_tokens


def patchify(img: torch.Tensor, patch: int) -> torch.Tensor:
    """``(B, C, H, W)`` -> ``(B, N, patch * patch * C)``, rows of patches in grid order."""
    b, c, h, w = img.shape
    x = img.reshape(b, c, h // patch, patch, w // patch, patch)
    return x.permute(0, 2, 4, 3, 5, 1).reshape(b, (h // patch) * (w // patch), patch * patch * c)


def random_masks(batch: int, num_patches: int, ratio: float, generator: torch.Generator | None = None):
    """``(batch, num_patches)`` bool, True on ``round(ratio * num_patches)`` patches per row
    chosen uniformly (at least one patch stays visible and at least one is hidden)."""
    n_hidden = min(max(round(ratio * num_patches), 1), num_patches - 1)
    order = torch.rand(batch, num_patches, generator=generator).argsort(dim=1)
    return order < n_hidden


class CroCoNet(nn.Module):
    """CroCo's network on a pairwise config (only the encoder and decoder fields are used)."""

    def __init__(self, cfg: PairwiseConfig):
        super().__init__()
        self.cfg = cfg
        # PairwiseNet's blocks under its names: pairwise_from_croco copies them across by name
        self.mask_token = nn.Parameter(torch.empty(1, 1, cfg.dec_embed_dim).normal_(std=0.02))
        self.patch_embed = PairwisePatchEmbed(cfg.patch_size, cfg.enc_embed_dim)
        self.enc_blocks = PairwiseNet._encoder(cfg)
        self.enc_norm = layer_norm(cfg.enc_embed_dim)
        self.decoder_embed = nn.Linear(cfg.enc_embed_dim, cfg.dec_embed_dim)
        self.dec_blocks = PairwiseNet._decoder(cfg)
        self.dec_norm = layer_norm(cfg.dec_embed_dim)
        self.prediction_head = nn.Linear(cfg.dec_embed_dim, cfg.patch_size**2 * 3)

    def forward(self, img1: torch.Tensor, img2: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
        """Predicted pixels ``(B, N, p * p * 3)`` of every patch of ``img1`` (the loss reads the
        hidden ones), from its visible patches and all of ``img2``."""
        b = img1.shape[0]
        x1, pos = self.patch_embed(img1, None)
        x2, _ = self.patch_embed(img2, None)
        n, c = x1.shape[1:]
        if masks.shape != (b, n):
            raise ValueError(f"masks {tuple(masks.shape)}: expected ({b}, {n}), one flag per patch of view 1")
        keep = ~masks
        n_vis = int(keep[0].sum())
        if not bool((keep.sum(1) == n_vis).all()):
            raise ValueError("every row of masks must hide the same number of patches")
        vis = encode_tokens(
            self.enc_blocks, self.enc_norm, x1[keep].view(b, n_vis, c), pos[keep].view(b, n_vis, 2), self.cfg
        )
        ref = encode_tokens(self.enc_blocks, self.enc_norm, x2, pos, self.cfg)
        dt = weight_dtype(self.decoder_embed)
        vis, ref = (self.decoder_embed(t.to(dt)).float() for t in (vis, ref))
        f1 = self.mask_token.to(vis.dtype).expand(b, n, -1).clone()
        f1[keep] = vis.reshape(-1, vis.shape[-1])
        rope = rope_table(pos, self.cfg.dec_embed_dim // self.cfg.dec_num_heads, self.cfg.rope_base)
        rope = rope.to(weight_dtype(self.dec_blocks[0].attn.qkv))
        for blk in self.dec_blocks:
            f1 = blk(f1, ref, rope, rope)  # view 2's tokens stay the encoder's in every block
        return self.prediction_head(self.dec_norm(f1))

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
