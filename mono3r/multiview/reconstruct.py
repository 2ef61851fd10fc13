"""``reconstruct``: photos -> :class:`~mono3r.io.scene.Scene` (the ``mono3r reconstruct`` command)."""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np
import torch

from ..checkpoints.registry import DEFAULT_MODEL, resolve_hub
from ..io.images import View, load_images
from ..io.scene import Scene
from ..models import Mono3R, PairwiseNet, Refiner, RefinerConfig
from ..models.cpu_inference import WINOGRAD_MIN_CHANNELS, optimize_for_cpu_inference_
from ..models.fusion import MonoFusionNet
from ..models.layers.precision import cpu_has_native, half_precision_compute
from .align import global_align
from .inference import PAIR_DTYPES, StagedModel, distributed_world, pair_bytes, run_pairs_distributed
from .pairs import image_descriptors, is_retrieval, make_pairs, max_images_for, retrieval_pairs


def load_model(checkpoint, mono=None) -> PairwiseNet | Mono3R:
    """A Mono3R checkpoint (ours), one of the paper's ablation variants (ours, kind
    ``mono-fusion``: a :class:`~mono3r.models.fusion.MonoFusionNet`), or a DUSt3R checkpoint (+
    optional MoGe one: fresh refiner). Each may be a path, a shipped name or a Hugging Face repo
    id / alias."""
    checkpoint, mono = resolve_hub(checkpoint), resolve_hub(mono)
    from ..checkpoints import load_pairwise
    from ..checkpoints.mono3r import load_fusion

    kind = _bundled_kind(checkpoint, mono)
    if kind == "mono-fusion":
        return load_fusion(checkpoint)
    if kind == "mono3r":
        return Mono3R.load(checkpoint)
    if mono is not None:
        return Mono3R.from_checkpoints(pairwise=checkpoint, monocular=mono)
    return load_pairwise(checkpoint)


def trained_size(checkpoint) -> int:
    """The image size (long side, pixels) a checkpoint was trained at: from our format's header;
    512 for the official formats (whose 224 models say so in their names, not their headers)."""
    from ..checkpoints.dust3r import detect_format
    from ..checkpoints.state_dict import read_ours

    if detect_format(checkpoint) != "ours":
        return 512
    kind, config, _ = read_ours(checkpoint, prefix="\0")
    cfg = config.get("pairwise", config) if kind in _BUNDLED else config
    img = cfg.get("img_size", 512) if isinstance(cfg, dict) else 512
    return int(max(img) if isinstance(img, (list, tuple)) else img)


# Our file kinds that bring their own monocular branch, as named in the --mono error.
_BUNDLED = {"mono3r": "a Mono3R checkpoint", "mono-fusion": "an ablation variant"}


def _bundled_kind(checkpoint, mono=None) -> str | None:
    """``"mono3r"`` or ``"mono-fusion"`` (one of the paper's ablation variants) for a file in our
    format that brings its own monocular branch (from the header), else None; with such a file a
    separate ``mono`` checkpoint is an error."""
    from ..checkpoints.dust3r import detect_format
    from ..checkpoints.state_dict import ours_kind

    kind = ours_kind(checkpoint) if detect_format(checkpoint) == "ours" else None
    if kind not in _BUNDLED:
        return None
    if mono is not None:
        raise ValueError(f"{checkpoint} is {_BUNDLED[kind]} with its own monocular branch; drop --mono")
    return kind


UNTRAINED_REFINER_MESSAGE = (
    "--mono with a DUSt3R checkpoint builds an untrained refiner, which is the identity: the result equals "
    "the pairwise network alone (no monocular guidance) and takes longer. Use a trained Mono3R checkpoint "
    "(e.g. the shipped mono3r-mini) for mono-guided refinement."
)


def _slow_half_message(half: torch.dtype) -> str:
    if half == torch.bfloat16:
        return (
            "--dtype bf16: this CPU has no AMX or AVX512-BF16, so bf16 matmuls are emulated in fp32: "
            "bf16 numbers, no faster than --dtype fp32"
        )
    hint = "; --dtype bf16 is native here" if cpu_has_native(torch.bfloat16) else ""
    return (
        "--dtype fp16: this CPU has no AMX-FP16, so fp16 matmuls are emulated in fp32: fp16 numbers, "
        f"no faster than --dtype fp32{hint}"
    )


def staged_model(
    checkpoint,
    mono=None,
    half: torch.dtype | None = None,
    half_heads: bool = False,
    cpu: bool = True,
    check_pairwise=None,
) -> StagedModel:
    """A :class:`~mono3r.multiview.inference.StagedModel` over checkpoint files: each branch is
    read (and cast to ``half``, converted for CPU inference when ``cpu``) only when
    :func:`run_pairs` needs it. ``check_pairwise(net)`` runs right after the pairwise load."""
    from ..checkpoints import load_monocular, load_pairwise
    from ..checkpoints.mono3r import load_fusion, load_mono3r_part

    kind = _bundled_kind(checkpoint, mono)
    fused, own = kind == "mono-fusion", kind == "mono3r"

    def prepare(module, winograd: bool = True):
        if isinstance(module, Refiner):  # all heads, no transformer: half precision only with half_heads
            if half is not None and half_heads:
                module.half_precision_(half)
        elif half is not None:
            module.half_precision_(half, heads=half_heads)
        if cpu:
            optimize_for_cpu_inference_(module, winograd_min_channels=WINOGRAD_MIN_CHANNELS if winograd else 0)
        return module

    def pairwise():
        if fused:  # one network with its monocular branch inside, released with the encoder
            net = load_fusion(checkpoint)
        else:
            net = load_mono3r_part(checkpoint, "pairwise") if own else load_pairwise(checkpoint)
        if check_pairwise is not None:
            check_pairwise(net)
        if own or mono is not None:
            Mono3R.check_pairwise(net)
        return prepare(net, winograd=False)  # the heads' Winograd convs: in decode_phase

    def decode_phase(net: PairwiseNet) -> PairwiseNet:
        if cpu:  # converts only what the first pass left: the heads' 3x3 convs
            optimize_for_cpu_inference_(net)
        return net

    def monocular():
        return prepare(load_mono3r_part(checkpoint, "monocular") if own else load_monocular(mono))

    def refiner(net: PairwiseNet, mono_dim: int) -> Refiner:
        if own:
            ref = load_mono3r_part(checkpoint, "refiner")
            Mono3R.check_refiner(ref, net, mono_dim, source=str(checkpoint))
        else:
            ref = Refiner(RefinerConfig(pair_dim=net.cfg.dpt_last_dim, mono_dim=mono_dim))
        return prepare(ref)

    if own or mono is not None:
        return StagedModel(pairwise, monocular, refiner, decode_phase)
    return StagedModel(pairwise, prepare_decode=decode_phase)


DEFAULT_MIN_CONF = 3.0


def _common_crop(views: list[View]) -> tuple[list[View], bool]:
    """Centre-crop every view to the smallest common size (alignment needs one image size)."""
    shapes = {tuple(v.img.shape[-2:]) for v in views}
    if len(shapes) == 1:
        return views, False
    h = min(s[0] for s in shapes)
    w = min(s[1] for s in shapes)
    out = []
    for v in views:
        H, W = v.img.shape[-2:]
        out.append(v.cropped((H - h) // 2, (W - w) // 2, h, w))
    warnings.warn(
        f"the photos give network images of {len(shapes)} sizes ({', '.join(f'{a}x{b}' for b, a in sorted(shapes))}"
        f"); all are centre-cropped to {w}x{h} for alignment (each view's crop box is in cameras.json)",
        stacklevel=3,
    )
    return out, True


def _checkpoint_identity(ckpt) -> str | None:
    from .cache import file_identity

    if ckpt is None:
        return None
    return file_identity(ckpt) if Path(ckpt).exists() else str(ckpt)


def reconstruct(
    inputs,
    checkpoint=None,
    mono=None,
    model: PairwiseNet | Mono3R | None = None,
    graph: str = "complete",
    size: int | None = None,
    iters: int = 14,
    min_conf: float | None = None,
    device: str = "cpu",
    dtype: str | None = None,
    half_heads: bool = False,
    batch_size: int = 2,
    memory_gb: float | None = None,
    progress: bool = True,
    pair_dtype: str = "fp32",
    align_stride: int | str = "auto",
    cache=None,
) -> Scene | None:
    """Reconstruct a scene from images (a folder or a list of files). Under ``torchrun`` the
    pairs are spread over the ranks; rank 0 returns the scene, the others None.

    A model loaded here from ``checkpoint`` is ours: it is loaded one branch at a time
    (:func:`staged_model`; peak memory is the largest branch, not the sum) and, on CPU,
    converted by :func:`~mono3r.models.cpu_inference.optimize_for_cpu_inference_` (packed GEMM
    weights, channels-last convs); nothing of it is alive during global alignment. A
    ``model`` passed in is used as it is.

    ``min_conf``: the confidence a pixel needs to be exported (``Scene.mask``); None: 3, or the
    median confidence where that is lower.

    ``dtype`` 'bf16' / 'fp16' casts the transformer weights once; ``half_heads`` casts both
    branches' heads and the refiner too (faster, a little less accurate: see ``bench/multiview.py``).
    ``pair_dtype`` 'fp16' holds the pair predictions in float16 until alignment (half their
    memory; see ``bench/large.py --pair-dtype``). ``align_stride`` k runs global alignment's
    iterations on every k-th pixel, then fits every pixel (:func:`global_align`'s ``stride``;
    ``"auto"``: 1 up to about 40 views of 224 x 224, else 2).
    ``cache`` (a folder): encodings and pair predictions are written there as they are made, and
    a run killed part-way resumes from them with the same result
    (:class:`~mono3r.multiview.cache.InferenceCache`).
    """
    timings = {}
    t0 = time.perf_counter()
    dtype = None if dtype == "fp32" else dtype  # the CLI's default spelling of "no half precision"
    if pair_dtype not in PAIR_DTYPES:
        raise ValueError(f"pair_dtype {pair_dtype!r}: expected one of {sorted(PAIR_DTYPES)}")

    def check_size(pairwise: PairwiseNet):
        trained = max(pairwise.cfg.img_size)
        if trained in (224, 512) and size > trained:
            raise ValueError(
                f"the checkpoint was trained at {trained} px; --size {size} is larger (use --size {trained})"
            )

    model_given = model is not None  # else loaded here from checkpoint (and mono)
    if model is None:
        if checkpoint is None:
            checkpoint = DEFAULT_MODEL
        checkpoint, mono = resolve_hub(checkpoint), resolve_hub(mono)
        if size is None:
            size = trained_size(checkpoint)
        # Our own copy, loaded one branch at a time (see StagedModel). Half precision casts the
        # transformer weights once (heads stay float32 unless half_heads) instead of autocast,
        # which re-casts every weight on every call.
        half = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(dtype)
        cpu = torch.device(device).type == "cpu"
        if cpu and half is not None and not cpu_has_native(half):
            warnings.warn(_slow_half_message(half), stacklevel=2)
        model = staged_model(checkpoint, mono, half, half_heads, cpu=cpu, check_pairwise=check_size)
        if _bundled_kind(checkpoint) == "mono-fusion":
            model_name = f"ablation variant ({checkpoint}; monocular cues fused, no refiner)"
        elif model.load_monocular is None:
            model_name = f"pairwise only ({checkpoint})"
        elif mono is not None:
            # A DUSt3R checkpoint + MoGe: the refiner is built fresh, i.e. the identity.
            model_name = f"pairwise only ({checkpoint}) with an untrained (identity) refiner"
            warnings.warn(UNTRAINED_REFINER_MESSAGE, stacklevel=2)
        else:
            model_name = f"Mono3R ({checkpoint})"
        dtype = None
    else:
        half = None  # autocast_context in run_pairs handles dtype for a model given in float32
        net = model.pairwise if isinstance(model, Mono3R) else model
        size = size or max(net.cfg.img_size)
        check_size(net)
        if isinstance(model, MonoFusionNet):
            model_name = f"ablation {model.variant_name}"
        elif isinstance(model, Mono3R) and model.refiner.is_identity():
            model_name = "pairwise only (Mono3R with an untrained, identity refiner)"
        else:
            model_name = "Mono3R" if isinstance(model, Mono3R) else "pairwise only"
    timings["load model"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    views = load_images(inputs, size=size)
    if len(views) < 2:
        raise ValueError(f"reconstruction needs at least 2 images, got {len(views)}")
    views, cropped = _common_crop(views)
    timings["load images"] = time.perf_counter() - t0
    h, w = views[0].img.shape[-2:]
    if is_retrieval(graph):
        k = int(graph.split("-")[1])

        def pairs(encoding):  # once every image is encoded: from the encoder's descriptors
            return retrieval_pairs(image_descriptors(encoding.tokens), k)

        n_pairs = 2 * (k + 1) * len(views)  # at most: k neighbours + a tree edge per image, each way
    else:
        pairs = make_pairs(len(views), graph)
        n_pairs = len(pairs)
    budget = (memory_gb if memory_gb is not None else _available_gb()) * 1e9
    per_pair = pair_bytes(h, w, pair_dtype)
    if n_pairs * per_pair > 0.6 * budget:
        allowed = max_images_for(graph, int(0.6 * budget / per_pair)) if not is_retrieval(graph) else "fewer"
        raise MemoryError(
            f"{n_pairs} pairs of {h}x{w} need about {n_pairs * per_pair / 1e9:.1f} GB; with "
            f"{budget / 1e9:.1f} GB the '{graph}' graph allows about {allowed} images (try swin-5 or logwin-3"
            + (", or --pair-dtype fp16)" if pair_dtype == "fp32" else ")")
        )
    images = torch.cat([v.img for v in views])
    # Weights cast to half (the staged path) compute in it outside autocast too.
    # Under torchrun the pairs are split over the ranks; rank 0 gathers them and aligns.
    rank, world = distributed_world()
    inference_cache = None
    if cache is not None:
        if world > 1:
            raise ValueError("--cache is for one process; under torchrun leave it out")
        from .cache import InferenceCache, module_digest, tensor_digest

        if model_given:
            model_id = module_digest(model)
        else:
            model_id = [_checkpoint_identity(checkpoint), _checkpoint_identity(mono)]
        fingerprint = {
            "images": tensor_digest(images),
            "names": [v.name for v in views],
            "model": model_id,
            "size": [h, w],
            "dtype": dtype or "fp32",
            "pair_dtype": pair_dtype,
            "graph": graph,
        }
        inference_cache = InferenceCache(cache, fingerprint)
    with half_precision_compute(device, half):
        pred = run_pairs_distributed(
            model,
            images,
            pairs,
            batch_size=batch_size,
            device=device,
            dtype=dtype,
            progress=progress and rank == 0,
            timings=timings,
            pair_dtype=pair_dtype,
            **({"cache": inference_cache} if inference_cache is not None else {}),
        )
    if pred is None:  # a rank other than 0: its share is with rank 0
        return None
    t0 = time.perf_counter()
    res = global_align(pred, n_views=len(views), iters=iters, progress=progress, stride=align_stride)
    timings["global alignment"] = time.perf_counter() - t0
    rgb = np.stack([v.rgb for v in views])
    conf = res.conf.numpy()
    if min_conf is None:
        # DUSt3R's usual 3, unless most of this model's confidences are below it (the small
        # shipped models': a fixed 3 exported none of their points)
        min_conf = min(DEFAULT_MIN_CONF, float(np.median(conf)))
    return Scene(
        names=[v.name for v in views],
        images=rgb,
        pts3d=res.pts3d.numpy(),
        depth=res.depth.numpy(),
        conf=conf,
        mask=conf >= min_conf,
        cam2world=res.cam2world.double().numpy(),
        K=res.K.double().numpy(),
        photo_from_network=np.stack([v.photo_from_network for v in views]),
        photo_hw=np.array([v.original_hw for v in views], dtype=np.int64),
        info={
            "pairs": len(pred.edges),
            "graph": graph,
            "size": size,
            "cropped_to_common_size": cropped,
            "model": model_name,
            "min_conf": min_conf,
            "timings_s": timings,
            "alignment_loss": res.history[-1]["loss"],
        },
    )


def _available_gb() -> float:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) / 1e6
    except OSError:
        pass
    return 8.0
