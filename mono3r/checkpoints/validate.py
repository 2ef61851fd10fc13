"""Type and range checks of untrusted model configurations, run before anything is built.

A checkpoint's configuration (a DUSt3R model string, a Hugging Face ``config.json``, MoGe's
``model_config``, the JSON in our safetensors header) decides how much memory and time building
the model takes, so every field is checked against a small schema first: its type (``True`` is
not an integer, ``64.0`` is not a width, ``"3"`` is not a depth) and a bound a real model could
need (depth <= 256, width <= 16384). Errors name the file, the key, an excerpt of the value and
what was expected; untrusted text is never echoed beyond :data:`EXCERPT_CHARS` characters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..models.refine import ANCHORS
from .errors import CheckpointError

MAX_WIDTH = 16384  # channels, embedding widths, image sizes
MAX_DEPTH = 256  # blocks, layers, heads
EXCERPT_CHARS = 60


def excerpt(value, limit: int = EXCERPT_CHARS) -> str:
    """``repr(value)``, cut to ``limit`` characters (the rest summarised by its length)."""
    text = value if isinstance(value, str) else None
    r = repr(value) if text is None else repr(text[: limit + 1])
    if len(r) <= limit:
        return r
    total = len(text) if text is not None else len(r)
    return f"{r[:limit]}... ({total} characters)"


class _Bad(Exception):
    """Raised inside a spec: ``where`` is the key path below the spec's own key."""

    def __init__(self, where: str, value, expected: str):
        self.where, self.value, self.expected = where, value, expected


class Spec:
    def describe(self) -> str:
        raise NotImplementedError

    def check(self, value, where: str = ""):
        """Raise :class:`_Bad` unless ``value`` fits."""
        raise NotImplementedError


@dataclass
class Int(Spec):
    lo: int = 0
    hi: int = MAX_WIDTH

    def describe(self) -> str:
        return f"an integer in [{self.lo}, {self.hi}]"

    def check(self, value, where=""):
        if type(value) is not int or not self.lo <= value <= self.hi:
            raise _Bad(where, value, self.describe())


@dataclass
class Float(Spec):
    lo: float = -math.inf
    hi: float = math.inf
    allow_inf: bool = False

    def describe(self) -> str:
        kind = "a number (inf allowed)" if self.allow_inf else "a finite number"
        return kind if math.isinf(self.lo) and math.isinf(self.hi) else f"{kind} in [{self.lo}, {self.hi}]"

    def check(self, value, where=""):
        if type(value) not in (int, float) or math.isnan(value):
            raise _Bad(where, value, self.describe())
        if math.isinf(value):
            if not self.allow_inf:
                raise _Bad(where, value, self.describe())
            return
        if not self.lo <= value <= self.hi:
            raise _Bad(where, value, self.describe())


@dataclass
class Bool(Spec):
    def describe(self) -> str:
        return "true or false"

    def check(self, value, where=""):
        if type(value) is not bool:
            raise _Bad(where, value, self.describe())


@dataclass
class Str(Spec):
    choices: tuple[str, ...] | None = None
    max_len: int = 64

    def describe(self) -> str:
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        return f"a string of at most {self.max_len} characters"

    def check(self, value, where=""):
        if not isinstance(value, str) or len(value) > self.max_len or (self.choices and value not in self.choices):
            raise _Bad(where, value, self.describe())


@dataclass
class Null(Spec):
    def describe(self) -> str:
        return "null"

    def check(self, value, where=""):
        if value is not None:
            raise _Bad(where, value, self.describe())


@dataclass
class Seq(Spec):
    item: Spec
    min_len: int = 0
    max_len: int = MAX_DEPTH

    def describe(self) -> str:
        n = f"{self.min_len}" if self.min_len == self.max_len else f"{self.min_len} to {self.max_len}"
        return f"a list of {n} items, each {self.item.describe()}"

    def check(self, value, where=""):
        if not isinstance(value, (list, tuple)) or not self.min_len <= len(value) <= self.max_len:
            raise _Bad(where, value, self.describe())
        for i, v in enumerate(value):
            self.item.check(v, f"{where}[{i}]")


@dataclass
class Either(Spec):
    options: tuple[Spec, ...]

    def describe(self) -> str:
        return " or ".join(o.describe() for o in self.options)

    def check(self, value, where=""):
        for o in self.options:
            try:
                o.check(value, where)
                return
            except _Bad:
                continue
        raise _Bad(where, value, self.describe())


@dataclass
class Mapping(Spec):
    """A JSON object with these keys (all optional unless in ``required``); other keys are an
    error unless ``open``, in which case they are kept unchecked for the caller to judge."""

    fields: dict[str, Spec]
    required: tuple[str, ...] = ()
    open: bool = False
    max_keys: int = 64

    def describe(self) -> str:
        return "an object with keys from " + ", ".join(sorted(self.fields))

    def check(self, value, where=""):
        if not isinstance(value, dict) or len(value) > self.max_keys:
            raise _Bad(where, value, "a JSON object" if not isinstance(value, dict) else "at most 64 keys")
        for k in value:
            if not isinstance(k, str):
                raise _Bad(where, k, "string keys")
        missing = [k for k in self.required if k not in value]
        if missing:
            raise _Bad(f"{where}.{missing[0]}" if where else missing[0], None, "a required key (missing)")
        for k, v in value.items():
            sub = f"{where}.{k}" if where else k
            if k in self.fields:
                self.fields[k].check(v, sub)
            elif not self.open:
                raise _Bad(sub, v, f"no such key (known: {', '.join(sorted(self.fields))})")


def check_config(path, value, spec: Spec, what: str):
    """``value`` unchanged if it fits ``spec``, else a :class:`CheckpointError` naming ``path``,
    ``what`` (e.g. ``"model string"``) and the offending key."""
    try:
        spec.check(value)
        return value
    except _Bad as e:
        key = f" key {e.where!r}" if e.where else ""
        raise CheckpointError(path, f"{what}{key} = {excerpt(e.value)}: expected {e.expected}") from None


# --- the schemas --------------------------------------------------------------------------------

WIDTH = Int(1, MAX_WIDTH)
DEPTH = Int(1, MAX_DEPTH)
_MODE = Seq(Either((Str(max_len=16), Float(allow_inf=True))), 1, 3)

PAIRWISE_FIELDS = Mapping(
    {
        "img_size": Either((Int(16, MAX_WIDTH), Seq(Int(16, MAX_WIDTH), 2, 2))),
        "patch_size": Int(1, 64),
        "enc_embed_dim": WIDTH,
        "enc_depth": DEPTH,
        "enc_num_heads": DEPTH,
        "dec_embed_dim": WIDTH,
        "dec_depth": DEPTH,
        "dec_num_heads": DEPTH,
        "mlp_ratio": Float(1 / 16, 16.0),
        "norm_im2_in_dec": Bool(),
        "pos_embed": Str(max_len=16),
        "head_type": Str(("linear", "dpt")),
        "output_mode": Str(max_len=16),
        "depth_mode": _MODE,
        "conf_mode": _MODE,
        "freeze": Str(max_len=32),
        "landscape_only": Bool(),
        "patch_embed_cls": Str(("PatchEmbedDust3R", "ManyAR_PatchEmbed")),
        "dpt_feature_dim": WIDTH,
        "dpt_last_dim": WIDTH,
        "dpt_layer_dims": Seq(WIDTH, 4, 4),
        # accepted by upstream, no effect on weights or inference
        "mask_ratio": Float(0.0, 1.0),
        "norm_layer": Str(max_len=64),
    }
)

REFINER_FIELDS = Mapping(
    {
        "pair_dim": WIDTH,
        "mono_dim": WIDTH,
        "cond_dim": WIDTH,
        "point_dim": WIDTH,
        "head_dim": WIDTH,
        "stride": Int(1, 64),
        "iters": Int(1, 64),
        "anchor": Str(ANCHORS),
    }
)

_ENCODER_DIMS = Mapping(
    {
        "embed_dim": WIDTH,
        "depth": DEPTH,
        "num_heads": DEPTH,
        "num_register_tokens": Int(0, 64),
        "mlp_ratio": Float(1 / 16, 16.0),
    },
    required=("embed_dim", "depth", "num_heads"),
)
_LAYERS = Either((Int(1, MAX_DEPTH), Seq(Int(0, MAX_DEPTH - 1), 1, MAX_DEPTH)))
_REMAP = Either((Str(("linear", "sinh", "exp", "sinh_exp")), Bool()))
_TOKENS = Seq(Int(1, 1_000_000), 2, 2)
_NORM = Str(("none", "layer_norm", "group_norm", "instance_norm", "batch_norm"))

MOGE_V1_FIELDS = Mapping(
    {
        "encoder": Str(max_len=64),
        "encoder_dims": Either((_ENCODER_DIMS, Null())),
        "intermediate_layers": _LAYERS,
        "dim_proj": WIDTH,
        "dim_upsample": Seq(WIDTH, 1, 16),
        "dim_times_res_block_hidden": Int(1, 64),
        "num_res_blocks": Int(0, MAX_DEPTH),
        "remap_output": _REMAP,
        "res_block_norm": _NORM,
        "num_tokens_range": _TOKENS,
        "trained_area_range": Seq(Int(1, 10**9), 2, 2),
        "last_res_blocks": Int(0, MAX_DEPTH),
        "last_conv_channels": WIDTH,
        "last_conv_size": Int(1, 15),
        "mask_threshold": Float(0.0, 1.0),
        "output_mask": Bool(),
        "split_head": Bool(),
    },
    required=("encoder",),
    open=True,  # unknown keys: translate_config warns and drops them
)

_PER_LEVEL_WIDTH = Either((WIDTH, Null(), Seq(Either((WIDTH, Null())), 1, 16)))
_CONV_STACK = Mapping(
    {
        "dim_in": _PER_LEVEL_WIDTH,
        "dim_out": _PER_LEVEL_WIDTH,
        "dim_res_blocks": Seq(WIDTH, 1, 16),
        "num_res_blocks": Either((Int(0, MAX_DEPTH), Seq(Int(0, MAX_DEPTH), 1, 16))),
        "resamplers": Either((Str(max_len=32), Seq(Str(max_len=32), 0, 16))),
        "dim_times_res_block_hidden": Int(1, 64),
        "res_block_in_norm": _NORM,
        "res_block_hidden_norm": _NORM,
        "activation": Str(("relu",)),
    },
    required=("dim_in", "dim_res_blocks", "dim_out", "resamplers"),
)

MOGE_V2_FIELDS = Mapping(
    {
        "encoder": Mapping(
            {
                "backbone": Str(max_len=64),
                "intermediate_layers": _LAYERS,
                "dim_out": WIDTH,
                "backbone_dims": Either((_ENCODER_DIMS, Null())),
            },
            required=("backbone", "intermediate_layers", "dim_out"),
        ),
        "neck": _CONV_STACK,
        "points_head": _CONV_STACK,
        "mask_head": Either((_CONV_STACK, Null())),
        "normal_head": Either((_CONV_STACK, Null())),
        "scale_head": Either((Mapping({"dims": Seq(WIDTH, 2, 16)}, required=("dims",)), Null())),
        "remap_output": _REMAP,
        "num_tokens_range": _TOKENS,
    },
    required=("encoder", "neck", "points_head"),
    open=True,
)


# A model string is parsed only within these bounds (characters, bracket nesting).
MODEL_STRING_MAX_CHARS = 8192
MODEL_STRING_MAX_NESTING = 8
