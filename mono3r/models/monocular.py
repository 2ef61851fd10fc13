"""The monocular branch: MoGe v1 (paper §3.2) and v2, in the official parameter layout.

v1: image -> bicubic resize to ``num_tokens`` (sizes truncated) -> normalise -> bilinear to
multiples of 14 -> DINOv2 (last ``n`` blocks) -> 1x1 projections summed -> three x2 stages
(``ConvTranspose`` + conv, residual blocks, uv channels concatenated before each) -> resize
to the resized image, uv again -> point (3) and mask (1) convs -> bilinear to input size ->
``exp`` remap (``xy * e^z, e^z``). The 64-channel tap (Mono3R's ``F̂_i``) is the last stage's
output, ``(B, 64, 8h, 8w)`` for an ``h x w`` token grid.

v2: image -> bilinear straight to ``14 * grid`` (rounded grid) -> normalise -> DINOv2 ->
projections summed -> 5-level conv neck (uv at every level) -> point / mask / normal heads
(level-4 outputs, 16x grid) and a scale MLP on the class token. Its feature tap is the neck's
level-3 output (``dim_res_blocks[3]`` channels, 64 in the released models, at 8x the grid):
the same stride and width as v1's tap.

Inputs are ``(B, 3, H, W)`` in ``[0, 1]``. Points use OpenCV camera axes. v1's forward mask is
the raw head output (valid where ``> 0.5``); v2's is a sigmoid probability.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..geometry import depth_to_points_normalized, intrinsics_from_focal_center, normalized_view_plane_uv
from ..geometry.focal import recover_focal_shift
from .dinov2 import DINOv2
from .layers.conv import ResidualConvBlock, UpConv
from .layers.precision import half_precision_compute, half_precision_matmuls_
from .memory import activations_in_heap

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class MonocularOutput:
    """Raw forward outputs at input resolution (``feature`` at its own, token-grid-based size)."""

    points: torch.Tensor  # (B, H, W, 3) affine-invariant
    mask: torch.Tensor  # (B, H, W): v1 raw (valid > 0.5), v2 probability
    feature: torch.Tensor  # (B, C, h', w') 64-channel tap
    normal: torch.Tensor | None = None  # (B, H, W, 3) unit, v2 with a normal head
    metric_scale: torch.Tensor | None = None  # (B,) v2

    @property
    def valid(self) -> torch.Tensor:
        """Boolean validity ``(B, H, W)`` (``mask > 0.5`` for both versions)."""
        return self.mask > 0.5


@dataclass
class MonocularInference:
    """``infer`` results. Masked points/depth are ``+inf`` when ``apply_mask``."""

    points: torch.Tensor  # (B, H, W, 3) camera frame (metric for v2)
    depth: torch.Tensor  # (B, H, W)
    intrinsics: torch.Tensor  # (B, 3, 3) normalised (cx = cy = 0.5)
    mask: torch.Tensor  # (B, H, W) bool
    normal: torch.Tensor | None = None


def uv_channels(b: int, h: int, w: int, aspect: float, like: torch.Tensor) -> torch.Tensor:
    uv = normalized_view_plane_uv(w, h, aspect, dtype=like.dtype, device=like.device)
    return uv.permute(2, 0, 1)[None].expand(b, -1, -1, -1)


def remap_points(points: torch.Tensor, mode: str) -> torch.Tensor:
    """``points (B, H, W, 3)`` raw -> affine-invariant points."""
    if mode in ("linear", False):
        return points
    if mode in ("sinh", True):
        return torch.sinh(points)
    xy, z = points.split([2, 1], dim=-1)
    if mode == "exp":
        z = torch.exp(z)
        return torch.cat([xy * z, z], dim=-1)
    if mode == "sinh_exp":
        return torch.cat([torch.sinh(xy), torch.exp(z)], dim=-1)
    raise ValueError(f"unknown remap_output {mode!r}")


def feature_to_image(feature: torch.Tensor, size: tuple[int, int], valid: torch.Tensor | None = None) -> torch.Tensor:
    """Mono3R's ``F̂_i``: bilinear resize (``align_corners=False``) to ``size``, zero where invalid.

    ``feature (B, C, h, w)``, ``valid (B, H, W)`` bool -> ``(B, C, H, W)``.
    """
    f = F.interpolate(feature, size, mode="bilinear", align_corners=False)
    if valid is not None:
        f = f * valid[:, None].to(f.dtype)
    return f


class MonocularBase(nn.Module):
    """Shared ``infer``: focal/shift recovery, intrinsics, depth, re-projection, masks."""

    num_tokens_range: tuple[int, int]
    version: int

    def backbone_module(self) -> nn.Module:
        """The DINOv2 ViT."""
        raise NotImplementedError

    def head_modules(self) -> list[nn.Module]:
        """Everything after the backbone: projections, conv heads (and v2's scale MLP)."""
        raise NotImplementedError

    def half_precision_(self, dtype: torch.dtype = torch.bfloat16, heads: bool = False):
        """Mixed precision, in place. The DINOv2 backbone's linear and conv weights go to
        ``dtype``, its norms, tokens and residual stream stay float32
        (:func:`~mono3r.models.layers.half_precision_matmuls_`). The conv heads stay float32
        unless ``heads``: then they run wholly in ``dtype`` (5-6x faster convs on CPUs with
        AMX; ``bench/monocular.py`` prints the difference). Outputs are always float32."""
        half_precision_matmuls_(self.backbone_module(), dtype)
        if heads:
            for m in self.head_modules():
                m.to(dtype)
        return self

    def tokens_for_level(self, resolution_level: int) -> int:
        lo, hi = self.num_tokens_range
        return int(lo + (resolution_level / 9) * (hi - lo))

    @torch.no_grad()
    @activations_in_heap()  # full-resolution head maps reach 100+ MB: reuse their pages
    def infer(
        self,
        image: torch.Tensor,
        fov_x: float | torch.Tensor | None = None,
        resolution_level: int = 9,
        num_tokens: int | None = None,
        apply_mask: bool = True,
        force_projection: bool = True,
        autocast_dtype: torch.dtype | None = None,
    ) -> MonocularInference:
        """Camera-space geometry from ``image (B, 3, H, W)`` or ``(3, H, W)`` in ``[0, 1]``.

        Runs in float32 unless ``autocast_dtype`` (bf16 / fp16) is given; post-processing is
        always float32. ``fov_x`` in degrees fixes the focal and solves only the shift.
        """
        single = image.dim() == 3
        if single:
            image = image[None]
        image = image.float()
        h, w = image.shape[-2:]
        aspect = w / h
        if num_tokens is None:
            num_tokens = self.tokens_for_level(resolution_level)
        half = autocast_dtype is not None
        with (
            torch.autocast(image.device.type, dtype=autocast_dtype or torch.bfloat16, enabled=half),
            half_precision_compute(image.device, autocast_dtype),
        ):
            out = self.forward(image, num_tokens)
        points = out.points.float()
        valid = out.mask.float() > 0.5
        if fov_x is None:
            focal, shift = recover_focal_shift(points, valid)
        else:
            fov = torch.as_tensor(fov_x, dtype=points.dtype, device=points.device)
            focal = aspect / (1 + aspect**2) ** 0.5 / torch.tan(torch.deg2rad(fov) / 2)
            focal = focal.reshape(-1).expand(points.shape[0])
            _, shift = recover_focal_shift(points, valid, focal=focal)
        diag = (1 + aspect**2) ** 0.5
        intrinsics = intrinsics_from_focal_center(focal / 2 * diag / aspect, focal / 2 * diag, 0.5, 0.5)
        depth = points[..., 2] + shift[:, None, None]
        if self.version == 2:
            valid = valid & (depth > 0)
        if force_projection:
            points = depth_to_points_normalized(depth, intrinsics)
        else:
            points = torch.cat([points[..., :2], depth[..., None]], dim=-1)
        normal = out.normal.float() if out.normal is not None else None
        if out.metric_scale is not None:
            points = points * out.metric_scale.float()[:, None, None, None]
            depth = depth * out.metric_scale.float()[:, None, None]
        if apply_mask:
            points = torch.where(valid[..., None], points, torch.inf)
            depth = torch.where(valid, depth, torch.inf)
            if normal is not None:
                normal = torch.where(valid[..., None], normal, torch.zeros_like(normal))
        res = MonocularInference(points, depth, intrinsics, valid, normal)
        if single:
            res = MonocularInference(*(None if v is None else v[0] for v in (points, depth, intrinsics, valid, normal)))
        return res


# --------------------------------------------------------------------------------------- v1
class HeadV1(nn.Module):
    def __init__(
        self,
        num_features: int,
        dim_in: int,
        dim_proj: int,
        dim_upsample: list[int],
        hidden_mult: int,
        num_res_blocks: int,
        res_block_norm: str,
        last_res_blocks: int,
        last_conv_channels: int,
        last_conv_size: int,
    ):
        super().__init__()
        self.projects = nn.ModuleList([nn.Conv2d(dim_in, dim_proj, 1) for _ in range(num_features)])
        stages = []
        for d_in, d_out in zip([dim_proj] + list(dim_upsample[:-1]), dim_upsample):
            blocks = [
                ResidualConvBlock(d_out, d_out, hidden_mult * d_out, "layer_norm", res_block_norm)
                for _ in range(num_res_blocks)
            ]
            stages.append(nn.Sequential(UpConv(d_in + 2, d_out), *blocks))
        self.upsample_blocks = nn.ModuleList(stages)
        c = last_conv_channels

        def output_block(dim_out):
            return nn.Sequential(
                nn.Conv2d(dim_upsample[-1] + 2, c, 3, padding=1, padding_mode="replicate"),
                *[
                    ResidualConvBlock(c, c, hidden_mult * c, "layer_norm", res_block_norm)
                    for _ in range(last_res_blocks)
                ],
                nn.ReLU(),
                nn.Conv2d(c, dim_out, last_conv_size, padding=last_conv_size // 2, padding_mode="replicate"),
            )

        self.output_block = nn.ModuleList([output_block(3), output_block(1)])

    def forward(self, hidden: list[tuple[torch.Tensor, torch.Tensor]], image_hw: tuple[int, int]):
        """Returns ``(points_raw (B,3,H,W), mask_raw (B,1,H,W), tap (B,C,8h,8w))``."""
        img_h, img_w = image_hw
        gh, gw = img_h // 14, img_w // 14
        aspect = img_w / img_h
        dt = self.projects[0].weight.dtype
        x = sum(proj(t.to(dt).transpose(1, 2).unflatten(2, (gh, gw))) for proj, (t, _) in zip(self.projects, hidden))
        b = x.shape[0]
        for stage in self.upsample_blocks:
            x = stage(torch.cat([x, uv_channels(b, x.shape[-2], x.shape[-1], aspect, x)], dim=1))
        tap = x
        x = F.interpolate(x, (img_h, img_w), mode="bilinear", align_corners=False)
        x = torch.cat([x, uv_channels(b, img_h, img_w, aspect, x)], dim=1)
        return self.output_block[0](x), self.output_block[1](x), tap


class MoGeV1(MonocularBase):
    """MoGe-1. Constructor arguments are the checkpoint's ``model_config`` keys."""

    version = 1

    def __init__(
        self,
        encoder: str = "dinov2_vitb14",
        intermediate_layers: int | list[int] = 4,
        dim_proj: int = 512,
        dim_upsample=(256, 128, 128),
        dim_times_res_block_hidden: int = 1,
        num_res_blocks: int = 1,
        remap_output: str = "linear",
        res_block_norm: str = "group_norm",
        num_tokens_range=(1200, 2500),
        last_res_blocks: int = 0,
        last_conv_channels: int = 32,
        last_conv_size: int = 1,
        mask_threshold: float = 0.5,
        encoder_dims: dict | None = None,
    ):
        super().__init__()
        self.config = dict(locals())
        for k in ("self", "__class__"):
            self.config.pop(k, None)
        self.intermediate_layers = intermediate_layers
        self.remap_output = remap_output
        self.num_tokens_range = tuple(num_tokens_range)
        self.mask_threshold = mask_threshold
        self.backbone = DINOv2.from_name(encoder, encoder_dims)
        n = intermediate_layers if isinstance(intermediate_layers, int) else len(intermediate_layers)
        self.head = HeadV1(
            n,
            self.backbone.cfg.embed_dim,
            dim_proj,
            list(dim_upsample),
            dim_times_res_block_hidden,
            num_res_blocks,
            res_block_norm,
            last_res_blocks,
            last_conv_channels,
            last_conv_size,
        )
        self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))

    def backbone_module(self) -> nn.Module:
        return self.backbone

    def head_modules(self) -> list[nn.Module]:
        return [self.head]

    def preprocess(self, image: torch.Tensor, num_tokens: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns ``(backbone input (B,3,14h,14w), normalised resized image)``; the head works
        at the resized image's size. Sizes are truncated, not rounded, as upstream."""
        h, w = image.shape[-2:]
        f = ((num_tokens * 14**2) / (h * w)) ** 0.5
        rh, rw = int(h * f), int(w * f)
        x = F.interpolate(image, (rh, rw), mode="bicubic", align_corners=False, antialias=True)
        x = (x - self.image_mean) / self.image_std
        x14 = F.interpolate(x, (rh // 14 * 14, rw // 14 * 14), mode="bilinear", align_corners=False, antialias=True)
        return x14, x

    def forward(self, image: torch.Tensor, num_tokens: int) -> MonocularOutput:
        h, w = image.shape[-2:]
        x, resized = self.preprocess(image, num_tokens)
        hidden = self.backbone.intermediate_layers(x, self.intermediate_layers)
        points, mask, tap = self.head(hidden, tuple(resized.shape[-2:]))
        points = F.interpolate(points.float(), (h, w), mode="bilinear", align_corners=False)
        mask = F.interpolate(mask.float(), (h, w), mode="bilinear", align_corners=False)
        points = remap_points(points.permute(0, 2, 3, 1), self.remap_output)
        return MonocularOutput(points=points, mask=mask[:, 0], feature=tap.float())


# --------------------------------------------------------------------------------------- v2
def _per_level(value, n: int) -> list:
    return list(value) if isinstance(value, (list, tuple)) else [value] * n


class ConvStack(nn.Module):
    """Coarse-to-fine conv pyramid: per level, add a 1x1-projected input, residual blocks,
    emit an (optional) 1x1 output, then upsample x2 to the next level."""

    def __init__(
        self,
        dim_in,
        dim_res_blocks,
        dim_out,
        resamplers,
        dim_times_res_block_hidden: int = 1,
        num_res_blocks=1,
        res_block_in_norm: str = "layer_norm",
        res_block_hidden_norm: str = "group_norm",
        activation: str = "relu",
    ):
        super().__init__()
        if activation != "relu":
            raise ValueError(f"activation {activation!r}: only 'relu' is supported")
        n = len(dim_res_blocks)
        ins, outs, nres = _per_level(dim_in, n), _per_level(dim_out, n), _per_level(num_res_blocks, n)
        self.input_blocks = nn.ModuleList(
            [nn.Conv2d(i, d, 1) if i is not None else nn.Identity() for i, d in zip(ins, dim_res_blocks)]
        )
        self.resamplers = nn.ModuleList(
            [UpConv(a, b, k) for a, b, k in zip(dim_res_blocks[:-1], dim_res_blocks[1:], _per_level(resamplers, n - 1))]
        )
        self.res_blocks = nn.ModuleList(
            [
                nn.Sequential(
                    *[
                        ResidualConvBlock(
                            d, d, dim_times_res_block_hidden * d, res_block_in_norm, res_block_hidden_norm
                        )
                        for _ in range(k)
                    ]
                )
                for d, k in zip(dim_res_blocks, nres)
            ]
        )
        self.output_blocks = nn.ModuleList(
            [nn.Conv2d(d, o, 1) if o is not None else nn.Identity() for o, d in zip(outs, dim_res_blocks)]
        )

    def forward(self, inputs: list[torch.Tensor]) -> list[torch.Tensor]:
        outs = []
        x = None
        for i in range(len(self.res_blocks)):
            feat = self.input_blocks[i](inputs[i])
            x = feat if x is None else x + feat
            x = self.res_blocks[i](x)
            outs.append(self.output_blocks[i](x))
            if i < len(self.resamplers):
                x = self.resamplers[i](x)
        return outs


class EncoderV2(nn.Module):
    def __init__(self, backbone: str, intermediate_layers, dim_out: int, backbone_dims: dict | None = None):
        super().__init__()
        self.intermediate_layers = intermediate_layers
        self.backbone = DINOv2.from_name(backbone, backbone_dims)
        n = intermediate_layers if isinstance(intermediate_layers, int) else len(intermediate_layers)
        self.output_projections = nn.ModuleList([nn.Conv2d(self.backbone.cfg.embed_dim, dim_out, 1) for _ in range(n)])
        self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))

    def preprocess(self, image: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
        """Resize straight to ``14 * grid`` (bilinear, antialiased), *then* normalise."""
        x = F.interpolate(image, (rows * 14, cols * 14), mode="bilinear", align_corners=False, antialias=True)
        return (x - self.image_mean) / self.image_std

    def forward(self, image: torch.Tensor, rows: int, cols: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns summed projected features ``(B, dim_out, rows, cols)`` and the last class token."""
        x = self.preprocess(image, rows, cols)
        hidden = self.backbone.intermediate_layers(x, self.intermediate_layers)
        dt = self.output_projections[0].weight.dtype
        feats = sum(
            proj(t.to(dt).transpose(1, 2).unflatten(2, (rows, cols)))
            for proj, (t, _) in zip(self.output_projections, hidden)
        )
        return feats, hidden[-1][1].to(dt)


class MLP(nn.Sequential):
    def __init__(self, dims: list[int]):
        layers = []
        for a, b in zip(dims[:-2], dims[1:-1]):
            layers += [nn.Linear(a, b), nn.ReLU()]
        super().__init__(*layers, nn.Linear(dims[-2], dims[-1]))


class MoGeV2(MonocularBase):
    """MoGe-2. Constructor arguments are the checkpoint's ``model_config`` keys."""

    version = 2
    feature_level = 3

    def __init__(
        self,
        encoder: dict,
        neck: dict,
        points_head: dict | None = None,
        mask_head: dict | None = None,
        normal_head: dict | None = None,
        scale_head: dict | None = None,
        remap_output: str = "linear",
        num_tokens_range=(1200, 3600),
    ):
        super().__init__()
        self.config = copy.deepcopy(
            dict(
                encoder=encoder,
                neck=neck,
                points_head=points_head,
                mask_head=mask_head,
                normal_head=normal_head,
                scale_head=scale_head,
                remap_output=remap_output,
                num_tokens_range=list(num_tokens_range),
            )
        )
        self.remap_output = remap_output
        self.num_tokens_range = tuple(num_tokens_range)
        self.encoder = EncoderV2(**encoder)
        self.neck = ConvStack(**neck)
        for name, cfg in (("points_head", points_head), ("mask_head", mask_head), ("normal_head", normal_head)):
            if cfg is not None:
                setattr(self, name, ConvStack(**cfg))
        if scale_head is not None:
            self.scale_head = MLP(**scale_head)

    def backbone_module(self) -> nn.Module:
        return self.encoder.backbone

    def head_modules(self) -> list[nn.Module]:
        names = ("neck", "points_head", "mask_head", "normal_head", "scale_head")
        return [self.encoder.output_projections, *(getattr(self, n) for n in names if hasattr(self, n))]

    @staticmethod
    def token_grid(h: int, w: int, num_tokens) -> tuple[int, int]:
        aspect = w / h
        rows, cols = (num_tokens / aspect) ** 0.5, (num_tokens * aspect) ** 0.5
        if isinstance(rows, torch.Tensor):
            return int(rows.round()), int(cols.round())
        return round(rows), round(cols)

    def forward(self, image: torch.Tensor, num_tokens: int) -> MonocularOutput:
        b, _, h, w = image.shape
        aspect = w / h
        rows, cols = self.token_grid(h, w, num_tokens)
        feats, cls_token = self.encoder(image, rows, cols)
        levels = []
        for lvl in range(5):
            uv = uv_channels(b, rows * 2**lvl, cols * 2**lvl, aspect, feats)
            levels.append(torch.cat([feats, uv], dim=1) if lvl == 0 else uv)
        neck = self.neck(levels)
        outs = {}
        for name in ("points_head", "normal_head", "mask_head"):
            head = getattr(self, name, None)
            if head is None:
                outs[name] = None
                continue
            outs[name] = F.interpolate(head(neck)[-1].float(), (h, w), mode="bilinear", align_corners=False)
        points = outs["points_head"]
        points = remap_points(points.permute(0, 2, 3, 1), self.remap_output) if points is not None else None
        normal = outs["normal_head"]
        normal = F.normalize(normal.permute(0, 2, 3, 1), dim=-1) if normal is not None else None
        mask = outs["mask_head"]
        mask = mask[:, 0].sigmoid() if mask is not None else None
        scale = self.scale_head(cls_token)[:, 0].float().exp() if hasattr(self, "scale_head") else None
        return MonocularOutput(
            points=points, mask=mask, feature=neck[self.feature_level].float(), normal=normal, metric_scale=scale
        )


MonocularNet = MoGeV1 | MoGeV2
