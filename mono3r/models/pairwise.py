"""The pairwise branch: DUSt3R's asymmetric CroCo network (paper §3.1).

Reads top to bottom: patch embedding -> ViT encoder (shared by both views) -> two decoders
that advance in lockstep, each block attending to the other view's previous-layer tokens ->
one head per view (``linear`` or ``dpt``) -> ``exp`` depth / confidence post-processing.

Conventions
- Images ``(B, 3, H, W)`` normalised to ``[-1, 1]``; ``H`` and ``W`` multiples of the patch size.
- ``true_shape (B, 2)`` is each item's real ``(H, W)``. An item whose true shape is the
  transpose of the tensor's is a portrait image stored landscape (DUSt3R training batches);
  it is patchified transposed and its outputs are transposed back into the storage layout.
- Pointmaps ``(B, H, W, 3)`` channels-last; both views' points are in view 1's camera frame.
- Confidence ``1 + exp(c) >= 1``. The DPT feature (Mono3R's ``F_i``) is ``(B, C, H, W)``.
"""

from __future__ import annotations

import contextlib
import itertools
import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from .layers import (
    DecoderBlock,
    DPTCore,
    EncoderBlock,
    grid_positions,
    half_precision_matmuls_,
    layer_norm,
    rope_table,
    weight_dtype,
)
from .layers.patch_embed import PatchEmbed
from .memory import release_weights_

INF = math.inf


@dataclass
class PairwiseConfig:
    """Constructor arguments; names follow DUSt3R's ``AsymmetricCroCo3DStereo`` kwargs."""

    img_size: tuple[int, int] = (224, 224)
    patch_size: int = 16
    enc_embed_dim: int = 768
    enc_depth: int = 12
    enc_num_heads: int = 12
    dec_embed_dim: int = 512
    dec_depth: int = 8
    dec_num_heads: int = 16
    mlp_ratio: float = 4.0
    norm_im2_in_dec: bool = True
    pos_embed: str = "RoPE100"
    head_type: str = "linear"
    output_mode: str = "pts3d"
    depth_mode: tuple = ("exp", -INF, INF)
    conf_mode: tuple = ("exp", 1, INF)
    freeze: str = "none"
    landscape_only: bool = False
    patch_embed_cls: str = "PatchEmbedDust3R"
    # DPT internal widths: not expressible in upstream's model string or config.json.
    dpt_feature_dim: int = 256
    dpt_last_dim: int = 128
    dpt_layer_dims: tuple[int, int, int, int] = (96, 192, 384, 768)

    def __post_init__(self):
        self.img_size = tuple(
            int(s)
            for s in (self.img_size if isinstance(self.img_size, (tuple, list)) else (self.img_size, self.img_size))
        )
        self.depth_mode = tuple(self.depth_mode)
        self.conf_mode = tuple(self.conf_mode)
        self.dpt_layer_dims = tuple(self.dpt_layer_dims)
        if not self.pos_embed.startswith("RoPE"):
            raise ValueError(f"pos_embed={self.pos_embed!r}: only RoPE<freq> is supported (DUSt3R uses RoPE100)")
        if self.head_type not in ("linear", "dpt"):
            raise ValueError(f"head_type={self.head_type!r}: expected 'linear' or 'dpt'")
        if self.output_mode != "pts3d":
            raise ValueError(f"output_mode={self.output_mode!r}: only 'pts3d' is supported")
        if self.head_type == "dpt" and self.dec_depth < 4:
            raise ValueError("the DPT head needs dec_depth >= 4 (hooks at 0, L/2, 3L/4, L)")
        for name, n, d in (
            ("enc", self.enc_num_heads, self.enc_embed_dim),
            ("dec", self.dec_num_heads, self.dec_embed_dim),
        ):
            if d % n or (d // n) % 4:
                raise ValueError(f"{name}_embed_dim {d} / {name}_num_heads {n} must give a head_dim divisible by 4")

    @property
    def rope_base(self) -> float:
        return float(self.pos_embed[4:] or 100)

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


@dataclass
class PairwiseEncoding:
    """Encoder output for a batch of images (computed once per image in multi-view runs).

    tokens: ``(B, N, C_enc)`` after ``enc_norm``; positions: ``(B, N, 2)`` (row, col) int64;
    true_shape: ``(B, 2)`` int; image_hw: the stored tensor's ``(H, W)``; side: ``(B, N, C)``
    per-token input of the decoder, in the tokens' order (the monocular feature tokens of
    :class:`~mono3r.models.fusion.MonoFusionNet`'s decoder fusion), None for DUSt3R.
    """

    tokens: torch.Tensor
    positions: torch.Tensor
    true_shape: torch.Tensor
    image_hw: tuple[int, int]
    transposed: torch.Tensor | None = None  # (B,) bool: portrait stored landscape; None: none are
    side: torch.Tensor | None = None

    def __getitem__(self, idx) -> PairwiseEncoding:
        tr = None if self.transposed is None else self.transposed[idx]
        side = None if self.side is None else self.side[idx]
        return PairwiseEncoding(self.tokens[idx], self.positions[idx], self.true_shape[idx], self.image_hw, tr, side)

    @staticmethod
    def cat(items: list[PairwiseEncoding]) -> PairwiseEncoding:
        if len({e.image_hw for e in items}) != 1:
            raise ValueError("cannot batch encodings of different image sizes")
        if all(e.transposed is None for e in items):
            tr = None
        else:
            tr = torch.cat(
                [
                    e.transposed
                    if e.transposed is not None
                    else e.true_shape.new_zeros(len(e.true_shape), dtype=torch.bool)
                    for e in items
                ]
            )
        sides = [e.side for e in items]
        if any(s is None for s in sides) and not all(s is None for s in sides):
            raise ValueError("cannot batch encodings with and without decoder side inputs")
        return PairwiseEncoding(
            torch.cat([e.tokens for e in items]),
            torch.cat([e.positions for e in items]),
            torch.cat([e.true_shape for e in items]),
            items[0].image_hw,
            tr,
            None if sides[0] is None else torch.cat(sides),
        )


@dataclass
class PairwiseOutput:
    """pts1/pts2 ``(B, H, W, 3)`` in view 1's frame; conf ``(B, H, W)``; feat ``(B, C, H, W)`` or None."""

    pts1: torch.Tensor
    conf1: torch.Tensor
    pts2: torch.Tensor
    conf2: torch.Tensor
    feat1: torch.Tensor | None = None
    feat2: torch.Tensor | None = None
    extra: dict = field(default_factory=dict)


def postprocess_depth(xyz: torch.Tensor, mode: tuple) -> torch.Tensor:
    """Map raw ``(..., 3)`` to points; ``exp``: ``xyz / |xyz| * expm1(|xyz|)``."""
    kind, vmin, vmax = mode
    if kind == "linear":
        return xyz if (vmin == -INF and vmax == INF) else xyz.clip(vmin, vmax)
    # Explicit sum of squares: a strided channels-last vector_norm is ~10x slower on CPU.
    d = xyz.square().sum(dim=-1, keepdim=True).sqrt()
    unit = xyz / d.clip(min=1e-8)
    if kind == "square":
        return unit * d.square()
    if kind == "exp":
        return unit * torch.expm1(d)
    raise ValueError(f"unknown depth_mode {kind!r}")


def postprocess_conf(c: torch.Tensor, mode: tuple) -> torch.Tensor:
    """``exp``: ``vmin + exp(c)`` clipped at ``vmax``; ``sigmoid``: ``vmin + (vmax - vmin) * sigmoid(c)``."""
    kind, vmin, vmax = mode
    if kind == "exp":
        return vmin + c.exp().clip(max=vmax - vmin)
    if kind == "sigmoid":
        return (vmax - vmin) * torch.sigmoid(c) + vmin
    raise ValueError(f"unknown conf_mode {kind!r}")


class PairwisePatchEmbed(PatchEmbed):
    """Patch embedding that also returns positions ``(B, N, 2)`` and handles portrait images
    stored landscape (``transposed``) by patchifying them in their true orientation."""

    def forward(self, img: torch.Tensor, transposed: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        b, _, h, w = img.shape
        p = self.patch_size
        if h % p or w % p:
            raise ValueError(f"image size {h}x{w} is not a multiple of the patch size {p}")
        gh, gw = h // p, w // p
        if transposed is None:
            tokens = self.proj(img).flatten(2).transpose(1, 2)
            return tokens, grid_positions(b, gh, gw, img.device)
        # Portrait images stored landscape: patchify in their true orientation.
        tokens = img.new_empty(b, gh * gw, self.proj.out_channels)
        pos = torch.empty(b, gh * gw, 2, dtype=torch.long, device=img.device)
        keep = ~transposed
        if keep.any():
            tokens[keep] = self.proj(img[keep]).flatten(2).transpose(1, 2)
            pos[keep] = grid_positions(int(keep.sum()), gh, gw, img.device)
        tokens[transposed] = self.proj(img[transposed].transpose(-1, -2)).flatten(2).transpose(1, 2)
        pos[transposed] = grid_positions(int(transposed.sum()), gw, gh, img.device)
        return tokens, pos


def encode_tokens(
    blocks: nn.ModuleList, norm: nn.Module, x: torch.Tensor, pos: torch.Tensor, cfg: PairwiseConfig
) -> torch.Tensor:
    """The ViT encoder on patch tokens ``x (B, N, C_enc)`` at grid positions ``pos (B, N, 2)``:
    all of an image's tokens, or any subset of them (CroCo encodes the visible tokens of a
    masked image, :class:`~mono3r.models.croco.CroCoNet`); RoPE makes the order irrelevant.
    Returns ``(B, N, C_enc)`` after the final norm."""
    x = x.float()  # the residual stream is float32 whatever the weights (half_precision_)
    rope = rope_table(pos, cfg.enc_embed_dim // cfg.enc_num_heads, cfg.rope_base)
    rope = rope.to(weight_dtype(blocks[0].attn.qkv))
    for blk in blocks:
        x = blk(x, rope)
    return norm(x)


class LinearHead(nn.Module):
    """Per-token linear map to ``4 * p * p`` values, pixel-shuffled to ``(B, 4, H, W)``."""

    def __init__(self, dim: int, patch_size: int, num_channels: int = 4):
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Linear(dim, num_channels * patch_size**2)

    def forward(self, tokens: list[torch.Tensor], image_hw: tuple[int, int]) -> tuple[torch.Tensor, None]:
        x = self.proj(tokens[-1])
        p = self.patch_size
        b = x.shape[0]
        x = x.transpose(-1, -2).reshape(b, -1, image_hw[0] // p, image_hw[1] // p)
        return nn.functional.pixel_shuffle(x, p), None


class DPTHead(nn.Module):
    """DPT over decoder layers ``[0, L/2, 3L/4, L]`` of the token list (entry 0: encoder output)."""

    def __init__(self, cfg: PairwiseConfig):
        super().__init__()
        depth = cfg.dec_depth
        self.hooks = [0, depth * 2 // 4, depth * 3 // 4, depth]
        dec = cfg.dec_embed_dim
        self.dpt = DPTCore(
            dim_tokens=[cfg.enc_embed_dim, dec, dec, dec],
            num_channels=4,
            patch_size=cfg.patch_size,
            feature_dim=cfg.dpt_feature_dim,
            last_dim=cfg.dpt_last_dim,
            layer_dims=cfg.dpt_layer_dims,
        )

    def forward(self, tokens: list[torch.Tensor], image_hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        return self.dpt([tokens[k] for k in self.hooks], image_hw)


class PairwiseNet(nn.Module):
    """DUSt3R network. ``encode`` once per image, ``decode`` per pair, or ``forward`` for both."""

    def __init__(self, cfg: PairwiseConfig | None = None, **kwargs):
        super().__init__()
        cfg = cfg or PairwiseConfig(**kwargs)
        self.cfg = cfg
        # Never used at inference, but released checkpoints carry it; kept so keys match.
        self.mask_token = nn.Parameter(torch.zeros(1, 1, cfg.dec_embed_dim))
        self.patch_embed = PairwisePatchEmbed(cfg.patch_size, cfg.enc_embed_dim)
        self.enc_blocks = self._encoder(cfg)
        self.enc_norm = layer_norm(cfg.enc_embed_dim)
        self.decoder_embed = nn.Linear(cfg.enc_embed_dim, cfg.dec_embed_dim)
        self.dec_blocks = self._decoder(cfg)
        self.dec_norm = layer_norm(cfg.dec_embed_dim)
        self.dec_blocks2 = self._decoder(cfg)
        self.downstream_head1 = self._head(cfg)
        self.downstream_head2 = self._head(cfg)

    @staticmethod
    def _encoder(cfg: PairwiseConfig) -> nn.ModuleList:
        return nn.ModuleList(
            [EncoderBlock(cfg.enc_embed_dim, cfg.enc_num_heads, cfg.mlp_ratio) for _ in range(cfg.enc_depth)]
        )

    @staticmethod
    def _decoder(cfg: PairwiseConfig) -> nn.ModuleList:
        return nn.ModuleList(
            [
                DecoderBlock(cfg.dec_embed_dim, cfg.dec_num_heads, cfg.mlp_ratio, cfg.norm_im2_in_dec)
                for _ in range(cfg.dec_depth)
            ]
        )

    @staticmethod
    def _head(cfg: PairwiseConfig) -> nn.Module:
        if cfg.head_type == "linear":
            return LinearHead(cfg.dec_embed_dim, cfg.patch_size)
        return DPTHead(cfg)

    # ------------------------------------------------------------------ encoder
    def encode(self, img: torch.Tensor, true_shape: torch.Tensor | None = None) -> PairwiseEncoding:
        """Encode images ``(B, 3, H, W)`` in ``[-1, 1]``."""
        if self.patch_embed.proj.weight.is_meta and not img.is_meta:
            raise RuntimeError("this network's encoder weights were released (release_encoder_); it can only decode")
        b, _, h, w = img.shape
        img = img.to(self.patch_embed.proj.weight.dtype)
        if true_shape is None:
            true_shape = torch.tensor([[h, w]], device=img.device).expand(b, 2)
            transposed = None
        else:
            true_shape = torch.as_tensor(true_shape, device=img.device).reshape(b, 2)
            transposed = self._transposed(true_shape, h, w)
            transposed = transposed if bool(transposed.any()) else None
        x, pos = self.patch_embed(img, transposed)
        x = encode_tokens(self.enc_blocks, self.enc_norm, x, pos, self.cfg)
        return PairwiseEncoding(x, pos, true_shape, (h, w), transposed)

    @staticmethod
    def _transposed(true_shape: torch.Tensor, h: int, w: int) -> torch.Tensor:
        as_stored = (true_shape[:, 0] == h) & (true_shape[:, 1] == w)
        flipped = (true_shape[:, 0] == w) & (true_shape[:, 1] == h) & ~as_stored
        if not bool((as_stored | flipped).all()):
            raise ValueError(f"true_shape {true_shape.tolist()} matches neither {h}x{w} nor its transpose")
        return flipped

    # ------------------------------------------------------------------ decoder
    def decode_tokens(
        self, enc1: PairwiseEncoding, enc2: PairwiseEncoding
    ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Token lists the heads read: ``[enc_out, block_0, ..., dec_norm(block_{L-1})]`` per view."""
        hd = self.cfg.dec_embed_dim // self.cfg.dec_num_heads
        dt = weight_dtype(self.decoder_embed)
        f1, f2 = (self.decoder_embed(e.tokens.to(dt)).float() for e in (enc1, enc2))
        dt = weight_dtype(self.dec_blocks[0].attn.qkv)
        r1 = rope_table(enc1.positions, hd, self.cfg.rope_base).to(dt)
        r2 = rope_table(enc2.positions, hd, self.cfg.rope_base).to(dt)
        out1, out2 = [enc1.tokens], [enc2.tokens]
        for k, (blk1, blk2) in enumerate(zip(self.dec_blocks, self.dec_blocks2)):
            f1, f2 = self.decoder_input(k, f1, f2, enc1, enc2)
            # Lockstep: both blocks read the other view's tokens from the previous layer.
            f1, f2 = blk1(f1, f2, r1, r2), blk2(f2, f1, r2, r1)
            out1.append(f1)
            out2.append(f2)
        out1[-1] = self.dec_norm(out1[-1])
        out2[-1] = self.dec_norm(out2[-1])
        return out1, out2

    def decoder_input(
        self, k: int, f1: torch.Tensor, f2: torch.Tensor, enc1: PairwiseEncoding, enc2: PairwiseEncoding
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The tokens ``(B, N, C_dec)`` decoder block ``k`` of each view reads: unchanged in DUSt3R
        (a subclass fuses other inputs here, see :class:`~mono3r.models.fusion.MonoFusionNet`)."""
        return f1, f2

    def _run_head(self, head: nn.Module, tokens: list[torch.Tensor], enc: PairwiseEncoding):
        """Head per orientation group; results in storage layout ``(B, H, W, ...)``."""
        h, w = enc.image_hw
        dev = tokens[0].device.type
        # Heads run in their own (float32) precision, as upstream: autocast off ("meta" has none).
        head_dtype = next(itertools.chain(head.parameters(), head.buffers())).dtype  # buffers: packed heads
        with torch.autocast(device_type=dev if dev != "meta" else "cpu", enabled=False):
            tokens = [t.to(head_dtype) for t in tokens]
            transposed = enc.transposed
            if transposed is None:
                raw, feat = head(tokens, (h, w))
                return raw.permute(0, 2, 3, 1), feat
            b = tokens[0].shape[0]
            raw = feat = None
            for group, size in ((~transposed, (h, w)), (transposed, (w, h))):
                if not group.any():
                    continue
                r, f = head([t[group] for t in tokens], size)
                r = r.permute(0, 2, 3, 1)
                if size != (h, w):
                    r, f = r.transpose(1, 2), (f.transpose(-1, -2) if f is not None else None)
                if raw is None:
                    raw = r.new_empty(b, *r.shape[1:])
                    feat = f.new_empty(b, *f.shape[1:]) if f is not None else None
                raw[group] = r
                if f is not None:
                    feat[group] = f
            return raw, feat

    def decode(
        self, enc1: PairwiseEncoding, enc2: PairwiseEncoding, feature_dtype: torch.dtype = torch.float32
    ) -> PairwiseOutput:
        """Decode pairs from their encodings (row ``b`` of ``enc1`` pairs with row ``b`` of ``enc2``).
        Pointmaps and confidences are float32; the DPT features ``feature_dtype``."""
        tok1, tok2 = self.decode_tokens(enc1, enc2)
        raw1, feat1 = self._run_head(self.downstream_head1, tok1, enc1)
        raw2, feat2 = self._run_head(self.downstream_head2, tok2, enc2)
        raw1, raw2 = raw1.float(), raw2.float()
        feat1, feat2 = (f.to(feature_dtype) if f is not None else None for f in (feat1, feat2))
        dm, cm = self.cfg.depth_mode, self.cfg.conf_mode
        return PairwiseOutput(
            pts1=postprocess_depth(raw1[..., :3], dm),
            conf1=postprocess_conf(raw1[..., 3], cm),
            pts2=postprocess_depth(raw2[..., :3], dm),
            conf2=postprocess_conf(raw2[..., 3], cm),
            feat1=feat1,
            feat2=feat2,
        )

    def encode_pair(
        self,
        img1: torch.Tensor,
        img2: torch.Tensor,
        true_shape1: torch.Tensor | None = None,
        true_shape2: torch.Tensor | None = None,
    ) -> tuple[PairwiseEncoding, PairwiseEncoding]:
        """Both views; one encoder pass when the tensors share a shape."""
        if img1.shape[-2:] != img2.shape[-2:]:
            return self.encode(img1, true_shape1), self.encode(img2, true_shape2)
        b = img1.shape[0]
        ts = None
        if true_shape1 is not None or true_shape2 is not None:
            h, w = img1.shape[-2:]
            default = torch.tensor([[h, w]], device=img1.device).expand(b, 2)
            ts = torch.cat(
                [
                    torch.as_tensor(true_shape1 if true_shape1 is not None else default, device=img1.device).reshape(
                        b, 2
                    ),
                    torch.as_tensor(true_shape2 if true_shape2 is not None else default, device=img1.device).reshape(
                        b, 2
                    ),
                ]
            )
        enc = self.encode(torch.cat([img1, img2]), ts)
        return enc[:b], enc[b:]

    def forward(
        self,
        img1: torch.Tensor,
        img2: torch.Tensor,
        true_shape1: torch.Tensor | None = None,
        true_shape2: torch.Tensor | None = None,
    ) -> PairwiseOutput:
        """Images ``(B, 3, H, W)`` in ``[-1, 1]``; see the module docstring for conventions."""
        return self.decode(*self.encode_pair(img1, img2, true_shape1, true_shape2))

    def encoder_modules(self) -> list[nn.Module]:
        return [self.patch_embed, self.enc_blocks, self.enc_norm]

    def release_encoder_(self) -> PairwiseNet:
        """Free the encoder's weights (about half of the network) once every image is encoded;
        :meth:`decode` still works, :meth:`encode` raises."""
        for m in self.encoder_modules():
            release_weights_(m)
        return self

    def half_precision_(self, dtype: torch.dtype = torch.bfloat16, heads: bool = False) -> PairwiseNet:
        """Mixed precision in place: the encoder's and decoder's linear and conv weights in
        ``dtype``, their norms and the residual stream float32
        (:func:`~mono3r.models.layers.half_precision_matmuls_`); the heads stay float32 (as
        upstream runs them) unless ``heads``. Faster and half the memory of autocast, which
        re-casts float32 weights on every call. Outputs are always float32."""
        for m in [*self.encoder_modules(), self.decoder_embed, self.dec_blocks, self.dec_blocks2, self.dec_norm]:
            half_precision_matmuls_(m, dtype)
        if heads:
            self.downstream_head1.to(dtype)
            self.downstream_head2.to(dtype)
        return self

    def num_parameters(self) -> int:
        """Unique parameters (aliased DPT convs counted once)."""
        return sum(p.numel() for p in self.parameters())


@contextlib.contextmanager
def cross_attention_scores(net: PairwiseNet) -> Iterator[list[tuple[int, int, torch.Tensor]]]:
    """Within the ``with`` block, every decoder block's cross-attention scores, in call order.

    Yields a list that fills with ``(view, block, logits)``: ``view`` 0 for the first view's
    decoder (its queries, the second view's keys), 1 for the second's; ``logits (B, heads, N, N)``
    as :meth:`~mono3r.models.layers.attention.CrossAttention.logits` gives them, with gradient.
    The hooks are removed on leaving, also on an error.
    """
    found: list[tuple[int, int, torch.Tensor]] = []
    hooks = []
    for view, blocks in enumerate((net.dec_blocks, net.dec_blocks2)):
        for k, blk in enumerate(blocks):

            def hook(mod, args, _out, view=view, k=k):
                found.append((view, k, mod.logits(*args)))

            hooks.append(blk.cross_attn.register_forward_hook(hook))
    try:
        yield found
    finally:
        for h in hooks:
            h.remove()
