"""Mono-guided refinement (paper §3.3): a ConvGRU that corrects pairwise pointmaps using the
Sim(3)-aligned monocular pointmap, the two branches' features, the confidence and the image.

Choices where the paper is silent (each needed for the method to work as described):
- **Resolution.** The GRU runs at 1/``stride`` of the image (stride 4: 56x56 at 224) so that
  refinement costs a small fraction of the pairwise branch (see ``flops_per_pair``). Inputs go
  down by a learned ``stride x stride`` patchify conv; the residual comes back up by a learned
  sub-pixel (pixel-shuffle) decoder, so every pixel gets its own offset.
- **Current estimate in every step.** ``E_cond`` encodes the static inputs
  ``[M_i, F̂_i, F_i, log w_i, I_i]`` once; a small point encoder adds ``[P^j, M_i - P^j]`` at each
  step, so later iterations see (and can correct) the error of earlier ones. ``x_S^j`` is the
  concatenation of both.
- **Context.** ``c_z, c_r, c_h`` are a 3x3 conv of the condition feature, as in RAFT.
- **Hidden state.** ``h^0 = tanh(F̂_i)`` with ``F̂_i`` average-pooled to the GRU resolution, so the
  hidden width equals the monocular feature width (64).
- **Scale equivariance.** Pairwise pointmaps have arbitrary scale: ``P^0`` and ``M`` are divided
  by ``z``, the mean distance to the origin of the valid ``P^0`` points of both views, refined,
  and multiplied back, so scaling the inputs by ``k`` scales the output by ``k``.
- **Identity at init.** The residual head's last conv starts at zero: an untrained refiner
  returns ``P^0`` exactly.
- **Views.** One module serves both views (weights shared); a constant channel tells the
  reference view (1) from the other (0).

One option is ours, not the paper's (``RefinerConfig.anchor``, default ``"none"``: the paper's
refinement). With ``"sim3"`` every iterate is mapped back onto ``P^0`` by the similarity that
fits it best (confidence-weighted Umeyama, the weights the monocular alignment uses): the
refinement may reshape a view but not move, turn or rescale it within the pair, so the relative
pose that global alignment reads off the pair stays the pairwise branch's. Measured reason: a
refiner guided by a monocular branch it was not trained with moved view 2 as a whole by 6 % of
its depth and rescaled it by 3 %, which broke outdoor cameras (``bench/refiner_motion.py``).

Shapes: pointmaps ``(B, H, W, 3)``; features ``(B, C, H, W)``; conf/masks ``(B, H, W)``;
images ``(B, 3, H, W)`` in ``[-1, 1]``. ``H, W`` must be multiples of ``stride``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..geometry.sim3 import umeyama

ANCHORS = ("none", "sim3")


@dataclass
class RefinerConfig:
    pair_dim: int = 128  # F_i channels (DPT last_dim)
    mono_dim: int = 64  # F̂_i channels; also the GRU hidden width
    cond_dim: int = 96
    point_dim: int = 64
    head_dim: int = 128
    stride: int = 4
    iters: int = 2
    anchor: str = "none"  # "none" (the paper) or "sim3": see the module docstring

    def __post_init__(self):
        if self.anchor not in ANCHORS:
            raise ValueError(f"anchor={self.anchor!r}: expected one of {ANCHORS}")

    def to_dict(self) -> dict:
        return asdict(self)


class ConvGRU(nn.Module):
    """The paper's gates: ``z, r = σ(Conv([h, x]) + c)``, ``h̃ = tanh(Conv([r⊙h, x]) + c_h)``,
    ``h' = (1 - z) ⊙ h + z ⊙ h̃``.

    A zero-padded conv is linear in its input, so ``Conv([h, x]) = Conv_h(h) + Conv_x(x)`` with
    the weight split by input channels. The gates are evaluated that way: no ``[h, x]``
    concatenation is built, the ``x`` part of all three gates is one conv
    (:meth:`input_terms`), and the caller computes the parts of ``x`` that do not change over
    the iterations once. The parameters keep the plain layout (input channels ``[h | x]``).
    """

    # Read as weights, not called: inference conversions must keep them nn.Conv2d.
    direct_weight_layers = ("convz", "convr", "convh")

    def __init__(self, hidden: int, inp: int):
        super().__init__()
        self.hidden = hidden
        self.convz = nn.Conv2d(hidden + inp, hidden, 3, padding=1)
        self.convr = nn.Conv2d(hidden + inp, hidden, 3, padding=1)
        self.convh = nn.Conv2d(hidden + inp, hidden, 3, padding=1)

    def input_weights(self, start: int, channels: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Weight ``(3 * hidden, channels, 3, 3)`` and bias of the three gates' convs restricted
        to input channels ``start .. start + channels`` of the input part, ``[z | r | h̃]``."""
        lo, hi = self.hidden + start, self.hidden + start + channels
        gates = (self.convz, self.convr, self.convh)
        return torch.cat([g.weight[:, lo:hi] for g in gates]), torch.cat([g.bias for g in gates])

    def input_terms(self, x: torch.Tensor, start: int = 0, bias: bool = False) -> torch.Tensor:
        """The three gates' convs of ``x (B, C, h, w)``, input channels ``start .. start + C``
        of ``x``'s part of the gate input; plus the biases if ``bias``. ``(B, 3 * hidden, h, w)``
        in ``[z | r | h̃]`` order."""
        w, b = self.input_weights(start, x.shape[1])
        return F.conv2d(x, w, b if bias else None, padding=1)

    def forward(self, h: torch.Tensor, x_terms: torch.Tensor) -> torch.Tensor:
        """``h (B, hidden, h, w)``; ``x_terms``: everything that does not depend on ``h`` (the
        :meth:`input_terms` of the input, biases and context), ``(B, 3 * hidden, h, w)``."""
        n = self.hidden
        xz, xr, xh = x_terms.chunk(3, dim=1)
        hz, hr = F.conv2d(h, torch.cat([self.convz.weight[:, :n], self.convr.weight[:, :n]]), padding=1).chunk(2, 1)
        z = torch.sigmoid(hz + xz)
        r = torch.sigmoid(hr + xr)
        h_tilde = torch.tanh(F.conv2d(r * h, self.convh.weight[:, :n], padding=1) + xh)
        return (1 - z) * h + z * h_tilde


class Refiner(nn.Module):
    # Read as weights, not called (see forward): inference conversions must keep them nn.Conv2d.
    direct_weight_layers = ("context",)

    def __init__(self, cfg: RefinerConfig | None = None, **kwargs):
        super().__init__()
        cfg = cfg or RefinerConfig(**kwargs)
        self.cfg = cfg
        s = cfg.stride
        static_in = 3 + cfg.mono_dim + cfg.pair_dim + 1 + 3 + 1  # M, F̂, F, log w, I, view flag
        self.cond_encoder = nn.Sequential(
            nn.Conv2d(static_in, cfg.cond_dim, s, stride=s),
            nn.ReLU(),
            nn.Conv2d(cfg.cond_dim, cfg.cond_dim, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(cfg.cond_dim, cfg.cond_dim, 3, padding=1),
        )
        self.context = nn.Conv2d(cfg.cond_dim, 3 * cfg.mono_dim, 3, padding=1)
        self.point_encoder = nn.Sequential(
            nn.Conv2d(6, cfg.point_dim, s, stride=s),
            nn.ReLU(),
            nn.Conv2d(cfg.point_dim, cfg.point_dim, 3, padding=1),
            nn.ReLU(),
        )
        self.gru = ConvGRU(cfg.mono_dim, cfg.cond_dim + cfg.point_dim)
        self.delta_head = nn.Sequential(
            nn.Conv2d(cfg.mono_dim, cfg.head_dim, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(cfg.head_dim, 3 * s * s, 3, padding=1),
        )
        nn.init.zeros_(self.delta_head[-1].weight)
        nn.init.zeros_(self.delta_head[-1].bias)

    def is_identity(self) -> bool:
        """True while the residual head's last conv is all zero: the refiner returns ``P^0``
        unchanged (as built, before training)."""
        last = self.delta_head[-1]
        return not bool(last.weight.detach().any()) and not bool(last.bias.detach().any())

    @staticmethod
    def pair_scale(pts1, pts2, valid1=None, valid2=None) -> torch.Tensor:
        """``(B,)`` mean distance to the origin of the valid points of both views (>= 1e-8)."""
        d = torch.cat([pts1.norm(dim=-1).flatten(1), pts2.norm(dim=-1).flatten(1)], dim=1)
        if valid1 is None:
            return d.mean(1).clamp_min(1e-8)
        m = torch.cat([valid1.flatten(1), valid2.flatten(1)], dim=1).to(d.dtype)
        return ((d * m).sum(1) / m.sum(1).clamp_min(1)).clamp_min(1e-8)

    @property
    def dtype(self) -> torch.dtype:
        return self.cond_encoder[0].weight.dtype

    def half_precision_(self, dtype: torch.dtype = torch.bfloat16) -> Refiner:
        """Convolutions in ``dtype``; the pointmap updates are still accumulated in the
        caller's precision (so a zero residual still leaves ``P^0`` unchanged)."""
        return self.to(dtype)

    def forward(
        self,
        pts: torch.Tensor,
        mono: torch.Tensor,
        mono_feat: torch.Tensor | Sequence[torch.Tensor],
        pair_feat: torch.Tensor | Sequence[torch.Tensor],
        conf: torch.Tensor,
        image: torch.Tensor,
        is_ref_view: torch.Tensor,
        scale: torch.Tensor,
        iters: int | None = None,
        anchor_weight: torch.Tensor | None = None,
    ) -> list[torch.Tensor]:
        """Refine one batch of views; returns ``[P^1, ..., P^N]`` each ``(B, H, W, 3)``.

        ``scale (B,)`` is the pair's normaliser (see ``pair_scale``); ``is_ref_view (B,)`` bool.
        ``anchor_weight (B, H, W)``: the per-pixel weights of the ``"sim3"`` anchor fit (default
        ``conf``); unused with ``anchor="none"``.
        The two feature maps may also be given as sequences of batch chunks (e.g. one per
        view of a pair): they are then never concatenated at full resolution.
        """
        b, h, w, _ = pts.shape
        s = self.cfg.stride
        if h % s or w % s:
            raise ValueError(f"refinement needs H, W divisible by {s}, got {h}x{w}")
        dt = self.dtype
        k = scale.to(pts.dtype)[:, None, None, None]
        cur = pts
        m = mono / k
        # The first conditioning conv (kernel = stride = s) is linear in its input, so it runs
        # on each input separately with its slice of the weight and the results are summed:
        # the same value as the conv of the concatenation, without materialising a
        # 200-channel full-resolution tensor per view (40 MB at 224, 250 MB at 512).
        chw = lambda t: t.permute(0, 3, 1, 2)  # noqa: E731
        first = self.cond_encoder[0]
        parts = [chw(m), mono_feat, pair_feat, conf.clamp_min(1e-6).log()[:, None], image]
        cond, c0 = first.bias[:, None, None], 0
        for part in parts:
            chunks = list(part) if isinstance(part, (list, tuple)) else [part]
            c1 = c0 + chunks[0].shape[1]
            wt = first.weight[:, c0:c1]
            cond = cond + _cat([_patchify_conv(c, wt, s) for c in chunks])
            c0 = c1
        # The view flag is constant over the image: its conv is a per-view bias.
        flag = is_ref_view.to(cond.dtype)[:, None, None, None]
        cond = cond + flag * first.weight[:, c0:].sum((1, 2, 3))[:, None, None]
        cond = self.cond_encoder[1:](cond)
        # Context and the gates' conv of the (fixed) conditioning features: once, not per step,
        # and as one conv (both are 3x3 convs of ``cond`` that get summed: so are their weights).
        wg, bg = self.gru.input_weights(0, cond.shape[1])
        fixed = F.conv2d(cond, self.context.weight + wg, self.context.bias + bg, padding=1)
        mono_chunks = list(mono_feat) if isinstance(mono_feat, (list, tuple)) else [mono_feat]
        hidden = torch.tanh(_cat([F.avg_pool2d(c.to(dt), s) for c in mono_chunks]))
        # An identity refiner leaves P^0 as it is: no fit (it would only add rounding).
        anchored = self.cfg.anchor == "sim3" and not self.is_identity()
        anchor_w = (conf if anchor_weight is None else anchor_weight).detach().reshape(b, -1)
        out = []
        for _ in range(self.cfg.iters if iters is None else iters):
            p = cur / k
            points = self.point_encoder(chw(torch.cat([p, m - p], dim=-1)).to(dt))
            hidden = self.gru(hidden, fixed + self.gru.input_terms(points, start=self.cfg.cond_dim))
            delta = F.pixel_shuffle(self.delta_head(hidden), s).permute(0, 2, 3, 1).to(cur.dtype)
            # Update in the caller's units, so a zero residual leaves P^j bit-for-bit unchanged.
            cur = cur + delta * k
            if anchored:
                cur = anchor_to(cur, pts, anchor_w)
            out.append(cur)
        return out

    def flops_per_view(self, h: int, w: int) -> int:
        """Multiply-adds x2 of the convolutions for one view at ``h x w`` (analytic, as
        evaluated: the gates' conv of the conditioning features is folded into the context
        conv, which runs once, not per step)."""
        cfg = self.cfg
        px = (h // cfg.stride) * (w // cfg.stride)  # every conv's output is at the GRU resolution

        def cost(*convs: nn.Conv2d) -> int:
            return sum(2 * c.in_channels * c.out_channels * c.kernel_size[0] * c.kernel_size[1] * px for c in convs)

        def convs(seq: nn.Sequential) -> list[nn.Conv2d]:
            return [c for c in seq if isinstance(c, nn.Conv2d)]

        gate = 2 * cfg.mono_dim * 9 * px  # per input channel, per gate
        once = cost(*convs(self.cond_encoder), self.context)
        each = cost(*convs(self.point_encoder), *convs(self.delta_head)) + 3 * gate * (cfg.mono_dim + cfg.point_dim)
        return once + cfg.iters * each


def anchor_to(x: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``x (B, H, W, 3)`` mapped by the similarity ``s R x + t`` that best fits it to ``target``
    (same shape) under ``weight (B, H*W)``: what is left of ``x - target`` is a change of
    shape, not of pose or scale. Solved in float32 at least, outside autocast; differentiable."""
    b, dt = x.shape[0], torch.promote_types(x.dtype, torch.float32)
    with torch.autocast(x.device.type, enabled=False):
        sim = umeyama(x.to(dt).reshape(b, -1, 3), target.to(dt).reshape(b, -1, 3), weight.to(dt))
        return sim.apply(x.to(dt)).to(x.dtype)


def _patchify_conv(x: torch.Tensor, w: torch.Tensor, s: int) -> torch.Tensor:
    """``conv2d(x, w, stride=s)`` in ``w``'s dtype. On CPU, torch 2.13's bf16 convolution gets
    kernel = stride >= 4 convs with exactly 16 input channels wrong (relative error about
    1.2, measured; 15, 17, 32, ... channels are right to 3e-3): those run in float32."""
    if x.device.type == "cpu" and w.dtype in (torch.bfloat16, torch.float16) and w.shape[1] == 16:
        return F.conv2d(x.float(), w.float(), stride=s).to(w.dtype)
    return F.conv2d(x.to(w.dtype), w, stride=s)


def _cat(chunks: list[torch.Tensor]) -> torch.Tensor:
    return chunks[0] if len(chunks) == 1 else torch.cat(chunks)
