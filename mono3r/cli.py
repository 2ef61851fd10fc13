"""The ``mono3r`` command line."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path


def _cmd_info(args) -> int:
    from .checkpoints import inspect_checkpoint

    info = inspect_checkpoint(args.checkpoint)
    print(f"file:             {args.checkpoint}")
    print(f"format:           {info.format}")
    print(f"model:            {info.kind}")
    print(f"architecture:     {info.architecture}")
    print(f"parameters:       {info.num_parameters:,}")
    for k, v in info.details.items():
        print(f"{k + ':':<18}{v}")
    return 0


def _cmd_reconstruct(args) -> int:
    import time

    from .checkpoints.registry import DEFAULT_MODEL
    from .io.export import export_all
    from .io.outdir import check_out, output_folder
    from .multiview import reconstruct

    check_out(args.out, args.overwrite)  # before minutes of work; again under the lock
    t0 = time.perf_counter()
    if args.checkpoint is None:
        print(f"model: {DEFAULT_MODEL} (the shipped default, trained on synthetic scenes; docs/model_card.md)")
    gt_file = args.gt
    if gt_file is None and len(args.images) == 1 and (Path(args.images[0]) / "gt.json").is_file():
        gt_file = str(Path(args.images[0]) / "gt.json")
    scene = reconstruct(
        args.images,
        checkpoint=args.checkpoint,
        mono=args.mono,
        graph=args.graph,
        size=args.size,
        iters=args.iters,
        min_conf=args.min_conf,
        device=args.device,
        dtype=args.dtype,
        half_heads=args.half_heads,
        pair_dtype=args.pair_dtype,
        align_stride=args.align_stride,
        cache=args.cache,
        batch_size=args.batch_size,
        progress=not args.quiet,
    )
    if scene is None:  # torchrun, a rank other than 0: its pairs went to rank 0, which writes
        return 0
    t1 = time.perf_counter()
    with output_folder(args.out, args.overwrite) as tmp:
        written = export_all(scene, tmp, depth_photo_size=args.depth_photo_size)
        files = {k: Path(args.out) / p.relative_to(tmp) for k, p in written.items()}
    t2 = time.perf_counter()
    info = scene.info
    print(
        f"views: {scene.num_views}  pairs: {info['pairs']} ({info['graph']})  size: {scene.hw[0]}x{scene.hw[1]}"
        f"  model: {info['model']}"
    )
    for stage, sec in info["timings_s"].items():
        print(f"  {stage:18s} {sec:8.2f} s")
    print(f"  {'exports':18s} {t2 - t1:8.2f} s")
    print(
        f"total {t2 - t0:.1f} s; mean confidence {scene.conf.mean():.3f}; "
        f"{100 * scene.mask.mean():.1f}% of pixels above --min-conf {scene.info['min_conf']:.3g}"
    )
    if not scene.mask.any():
        print(
            f"warning: no pixel reaches --min-conf {scene.info['min_conf']:.3g} (highest confidence "
            f"{scene.conf.max():.3f}): "
            "the point cloud and COLMAP points are empty; lower --min-conf",
            file=sys.stderr,
        )
    cut = []
    for k, name in enumerate(scene.names):
        x0, y0, x1, y1 = scene.photo_crop(k)
        ph, pw = scene.photo_hw[k]
        if (x1 - x0) * (y1 - y0) < 0.995 * pw * ph:
            cut.append(f"{name} ({x1 - x0:.0f}x{y1 - y0:.0f} of {pw}x{ph})")
    if cut:
        print(
            f"note: {len(cut)} photo(s) centre-cropped to the part the model saw, e.g. {cut[0]}; cameras.json and "
            "the COLMAP model are in the photos' pixels, with each crop box in cameras.json"
        )
    for k, p in files.items():
        print(f"  {k:8s} -> {p}")
    if gt_file is not None:
        _print_camera_errors(scene, gt_file)
    return 0


def _print_camera_errors(scene, gt_file: str) -> None:
    """Per-camera rotation and position errors against a gt.json (after global alignment)."""
    import json

    import numpy as np

    from .eval.metrics import camera_errors, pose_metrics

    try:
        gt = json.loads(Path(gt_file).read_text())
        by_name = {im["name"]: np.asarray(im["cam2world"], dtype=np.float64) for im in gt["images"]}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"--gt {gt_file}: not a gt.json with images[name, cam2world]: {e}") from None
    missing = [n for n in scene.names if n not in by_name]
    if missing:
        raise ValueError(f"--gt {gt_file}: no camera for {', '.join(missing[:5])}")
    true = np.stack([by_name[n] for n in scene.names])
    err = camera_errors(scene.cam2world, true)
    pm = pose_metrics(scene.cam2world, true)
    print(f"cameras vs {gt_file} (after the best global rotation / Sim(3) of the centres):")
    for n, r, c in zip(scene.names, err["rot_deg"], err["centre_err"]):
        print(f"  {n:24s} rotation {r:6.2f} deg   position {100 * c:6.1f} % of the trajectory size")
    print(
        f"  max rotation error {err['rot_deg'].max():.2f} deg; RRA@15 {pm['RRA@15']:.3f}  RTA@15 {pm['RTA@15']:.3f}"
        f"  mAA@30 {pm['mAA@30']:.3f}"
    )


def _cmd_synth(args) -> int:
    import time

    from .data.dataset import write_dataset
    from .data.splits import check_seeds
    from .io.outdir import check_out, output_folder

    check_seeds(args.split, args.seed, args.scenes)
    if args.texture_mix is not None:
        from .data.synthetic import TEXTURE_MIXES

        if args.texture_mix not in TEXTURE_MIXES:
            raise ValueError(f"--texture-mix {args.texture_mix!r}: expected one of {', '.join(TEXTURE_MIXES)}")
    check_out(args.out, args.overwrite)
    t0 = time.perf_counter()
    with output_folder(args.out, args.overwrite) as tmp:
        index = write_dataset(
            tmp,
            scenes=args.scenes,
            views=args.views,
            kind=args.kind,
            seed=args.seed,
            size=(args.height, args.width),
            progress=not args.quiet,
            vary_difficulty=args.vary_difficulty,
            texture_mix=args.texture_mix,
            trajectory=args.trajectory,
            baseline=args.baseline,
        )
        index = Path(args.out) / index.relative_to(tmp)
    dt = time.perf_counter() - t0
    n = args.scenes * args.views
    print(
        f"wrote {args.scenes} scenes x {args.views} views ({n} frames) in {dt:.1f} s ({n / dt:.1f} frames/s): {index}"
    )
    return 0


def _cmd_eval(args) -> int:
    from .eval.runner import evaluate
    from .io.outdir import folder_lock
    from .models.cpu_inference import optimize_for_cpu_inference_
    from .multiview.reconstruct import load_model

    model = load_model(args.checkpoint, args.mono)
    optimize_for_cpu_inference_(model)  # evaluation runs on CPU
    # --baseline: "dust3r" (the same weights, refinement off; the default), "none", or checkpoints
    given = args.baseline or ["dust3r"]
    baselines = {}
    for b in given:
        if b not in ("dust3r", "none"):
            baselines[b] = load_model(b)
            optimize_for_cpu_inference_(baselines[b])
    # An eval folder is resumable on purpose (finished sequences are kept): locked, not swapped;
    # shards write disjoint sequence files, so each shard holds a lock of its own.
    part = None if args.shard is None else f"shard-{args.shard[0]}-of-{args.shard[1]}"
    with folder_lock(args.out, part):
        summary = evaluate(
            args.benchmark,
            args.root,
            model,
            args.out,
            baseline="dust3r" if "dust3r" in given else None,
            name=args.checkpoint,
            baselines=baselines,
            classical=tuple(args.methods or ()),
            n_frames=args.frames,
            seed=args.seed,
            size=args.size,
            iters=args.iters,
            max_sequences=args.max_sequences,
            progress=not args.quiet,
            pose=args.pose,
            shard=args.shard,
        )
    print((Path(args.out) / "summary.md").read_text())
    print(f"total {summary['total_time_s']:.1f} s; per-sequence results in {args.out}")
    return 0


def _parse_data(specs: list[str]) -> list[tuple[str, float]]:
    """``DIR`` or ``DIR:WEIGHT`` -> ``(DIR, weight)``."""
    out = []
    for spec in specs:
        root, sep, w = spec.rpartition(":")
        if not sep or not root:
            root, w = spec, "1"
        try:
            weight = float(w)
        except ValueError:
            root, weight = spec, 1.0
        if not (weight > 0 and weight < float("inf")):
            raise ValueError(f"--data {spec!r}: the weight after ':' must be a positive number")
        out.append((root, weight))
    return out


def _cmd_train(args) -> int:

    from .data import DatasetMix, PairDataset, dust3r_dataset
    from .models import Mono3R
    from .train import CroCoTask, FusionTask, Mono3RTask, MonocularTask, PairwiseTask, StageSpec, TrainConfig, train
    from .train.stages import stage_weights

    if args.fusion != "refine" and args.stage != "mono3r":
        raise ValueError("--fusion applies to --stage mono3r only (the paper's Variant 1 / 2 of that stage)")
    spec = StageSpec(
        args.stage,
        train_decoder_blocks=args.train_decoder_blocks,
        trainable=args.trainable,
        refine_iters=args.refine_iters,
        fusion=args.fusion,
        refiner_width=args.refiner_width,
        match_weight=args.match_weight,
        refiner_anchor=args.refiner_anchor,
        local_weight=args.local_loss_weight,
        backbone_depth=args.backbone_depth,
        num_tokens=args.num_tokens,
        flip_prob=args.flip_prob,
        mask_ratio=args.mask_ratio,
        turn_prob=args.turn_pairs,
    )
    if args.match_weight and args.stage != "pairwise":
        raise ValueError("--match-weight applies to --stage pairwise only (it supervises its cross-attention)")
    if args.local_loss_weight and args.stage != "monocular":
        raise ValueError("--local-loss-weight applies to --stage monocular only (a term of MoGe's objective)")
    if args.backbone_depth is not None and args.stage != "monocular":
        raise ValueError("--backbone-depth applies to --stage monocular only (it grows the DINOv2 backbone)")
    if args.num_tokens is not None:
        if args.stage != "monocular":
            raise ValueError("--num-tokens applies to --stage monocular only (MoGe's varying token count)")
        lo, hi = args.num_tokens  # each >= 1 (parsed so)
        if lo > hi:
            raise ValueError(f"--num-tokens {lo} {hi}: expected 1 <= LO <= HI")
    if args.turn_pairs and args.stage != "pairwise":
        raise ValueError("--turn-pairs applies to --stage pairwise only (it replaces view 2 of training pairs)")
    if args.flip_prob and args.stage != "monocular":
        raise ValueError("--flip-prob applies to --stage monocular only (it mirrors the single images)")
    if args.new_blocks_lr_mult != 1.0 and (args.stage != "monocular" or args.backbone_depth is None):
        raise ValueError("--new-blocks-lr-mult applies to --stage monocular with --backbone-depth (the new blocks)")

    if args.mask_ratio != 0.9 and args.stage != "croco":
        raise ValueError("--mask-ratio applies to --stage croco only (the share of view 1 it hides)")
    if args.stage == "croco":
        if args.train_decoder_blocks is not None or args.trainable != "paper":
            raise ValueError("--stage croco trains its whole network: no --train-decoder-blocks / --trainable")
        task = CroCoTask(spec, _croco_init(args.init) if args.init else None)
    elif args.stage == "pairwise":
        task = PairwiseTask(spec, stage_weights(args.init, "pairwise") if args.init else None)
        if args.train_decoder_blocks is not None and not args.init:
            raise ValueError("--train-decoder-blocks with --stage pairwise fine-tunes a trained network: give --init")
    elif args.stage == "monocular":
        task = MonocularTask(spec, stage_weights(args.init, "monocular") if args.init else None)
    elif args.fusion != "refine":
        from .checkpoints.mono3r import load_fusion

        if args.init:
            task = FusionTask(spec, load_fusion(args.init))
        elif args.pairwise and args.monocular:
            task = FusionTask(
                spec, stage_weights(args.pairwise, "pairwise"), stage_weights(args.monocular, "monocular")
            )
        else:
            raise ValueError(f"--fusion {args.fusion} needs --pairwise CKPT and --monocular CKPT (or --init VARIANT)")
    else:
        if args.init:
            # --pairwise / --monocular beside --init replace that branch of the Mono3R model
            # (e.g. a better monocular branch under a trained refiner)
            m = Mono3R.load(args.init)
            pairwise = stage_weights(args.pairwise, "pairwise") if args.pairwise else m.pairwise
            monocular = stage_weights(args.monocular, "monocular") if args.monocular else m.monocular
            task = Mono3RTask(spec, pairwise, monocular, m.refiner)
        elif args.pairwise and args.monocular:
            task = Mono3RTask(
                spec, stage_weights(args.pairwise, "pairwise"), stage_weights(args.monocular, "monocular")
            )
        else:
            raise ValueError("--stage mono3r needs --pairwise CKPT and --monocular CKPT (or --init MONO3R)")
    res = (args.size, args.size)
    if args.overlap[0] > args.overlap[1]:
        raise ValueError(f"--overlap {args.overlap[0]} {args.overlap[1]}: LO must not exceed HI")
    if args.dataset != "synthetic" and args.overlap != [0.1, 1.0]:
        raise ValueError("--overlap selects pairs of synthetic data; the DUSt3R layouts bring their own pairs")
    sets, weights = [], []
    for root, w in _parse_data(args.data):
        if args.dataset == "synthetic":
            sets.append(PairDataset(root, resolution=res, overlap_range=tuple(args.overlap), seed=args.seed))
        else:
            sets.append(dust3r_dataset(args.dataset, root, resolution=res, seed=args.seed))
        weights.append(w)
    data = DatasetMix(sets, weights, epoch_size=args.epoch_size, seed=args.seed)
    cfg = TrainConfig(
        out=args.out,
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        warmup=args.warmup,
        weight_decay=args.weight_decay,
        seed=args.seed,
        save_every=args.save_every,
        log_every=args.log_every,
        time_budget_s=args.time_budget,
        device=args.device,
        precision=args.precision,
        num_workers=args.workers,
        fresh_lr_mult=args.refiner_lr_mult * args.new_blocks_lr_mult,
    )
    if args.refiner_lr_mult != 1.0 and args.stage != "mono3r":
        raise ValueError("--refiner-lr-mult applies to --stage mono3r only (the other stages have no refiner)")
    from .io.outdir import folder_lock

    # A run folder is resumable on purpose: locked against a second run, not swapped.
    with folder_lock(args.out) if int(os.environ.get("RANK", "0")) == 0 else contextlib.nullcontext():
        result = train(task, data, cfg, resume=not args.no_resume, progress=not args.quiet)
    h = result["history"]
    if int(os.environ.get("RANK", "0")) == 0:
        first = f"loss {h[0]['loss']:.4f} -> {h[-1]['loss']:.4f}; " if h else ""
        print(
            f"{args.stage}: {result['steps']} steps ({result['stopped']}); {first}"
            f"{result['pairs_per_s']:.2f} pairs/s; {len(data)} pairs in {len(sets)} dataset(s)"
        )
        print(f"  model  -> {Path(args.out) / 'model.safetensors'}")
        print(f"  state  -> {Path(args.out) / 'state.safetensors'} (resume: run the same command again)")
        print(f"  log    -> {Path(args.out) / 'log.jsonl'}, curves -> {Path(args.out) / 'curves.png'}")
    return 0


def _croco_init(path):
    """A CroCo network to continue pretraining: our ``croco`` file or a croco run's state."""
    from .checkpoints.croco import load_croco
    from .train.stages import croco_state_weights
    from .train.state import is_train_state

    return croco_state_weights(path) if is_train_state(path) else load_croco(path)


def _cmd_view(args) -> int:
    import webbrowser

    from .io.scene import Scene
    from .io.viewer import write_viewer

    target = Path(args.path)
    html = target / "viewer.html" if target.is_dir() else target.with_suffix(".html")
    scene_file = target / "scene.npz" if target.is_dir() else target
    if not html.is_file() or args.rebuild:
        write_viewer(Scene.load(scene_file), html)
    print(f"viewer: {html}")
    if not args.no_browser:
        webbrowser.open(html.resolve().as_uri())
    return 0


def _cmd_demo(args) -> int:
    from .demo import launch

    try:
        launch(args.host, args.port, open_browser=not args.no_browser)
    except ImportError as e:  # the optional extra is not installed: say how to get it
        raise ValueError(str(e)) from None
    return 0


def _finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if v != v or v in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number")
    return v


def _positive_float(text: str) -> float:
    v = _finite_float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a positive number")
    return v


def _non_negative_float(text: str) -> float:
    v = _finite_float(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number >= 0")
    return v


def _open_unit_float(text: str) -> float:
    v = _finite_float(text)
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number strictly between 0 and 1")
    return v


def _unit_float(text: str) -> float:
    v = _finite_float(text)
    if not 0 <= v <= 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number in [0, 1]")
    return v


def _stride(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        return _int_at_least(1)(text)
    except argparse.ArgumentTypeError as e:
        raise argparse.ArgumentTypeError(f"{e}: expected 'auto' or an integer >= 1") from None


def _device(text: str) -> str:
    """``cpu``, ``cuda``, ``cuda:N`` or ``mps``, checked against what this torch build can use."""
    import torch

    kind, _, index = text.partition(":")
    if kind not in ("cpu", "cuda", "mps") or (index and not index.isdigit()) or (index and kind != "cuda"):
        raise argparse.ArgumentTypeError(f"{text!r}: expected cpu, cuda, cuda:N or mps")
    if kind == "cuda":
        if not torch.cuda.is_available():
            raise argparse.ArgumentTypeError(f"{text!r}: this torch build sees no CUDA device (install a CUDA build)")
        if index and int(index) >= torch.cuda.device_count():
            raise argparse.ArgumentTypeError(f"{text!r}: only {torch.cuda.device_count()} CUDA device(s) visible")
    if kind == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise argparse.ArgumentTypeError(f"{text!r}: MPS is not available on this machine")
    return text


def _int_at_least(lo: int):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"{v} is below the minimum {lo}")
        return v

    return parse


def _shard(text: str) -> tuple[int, int]:
    from .eval.runner import parse_shard

    try:
        return parse_shard(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mono3r", description="Mono3R: monocular cues for geometric 3D reconstruction")
    sub = p.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="describe a checkpoint (DUSt3R .pth / HF folder, MoGe model.pt, ours)")
    info.add_argument("checkpoint", help="a file or folder, a shipped name (mono3r-mini) or a Hugging Face id / alias")
    info.set_defaults(func=_cmd_info)

    rec = sub.add_parser("reconstruct", help="reconstruct a scene from photos")
    rec.add_argument("images", nargs="+", help="image files and/or folders")
    rec.add_argument(
        "--checkpoint",
        help="Mono3R or DUSt3R checkpoint (.pth / HF folder / ours) or a shipped name: mono3r-mini (the default), "
        "dust3r-mini",
    )
    rec.add_argument(
        "--mono", help="MoGe model.pt to pair with a DUSt3R checkpoint (its refiner is untrained: the identity)"
    )
    rec.add_argument("--out", required=True, help="output folder (written whole when done, or not at all)")
    rec.add_argument("--overwrite", action="store_true", help="replace a non-empty --out (whole, not file by file)")
    rec.add_argument("--graph", default="complete", help="complete | swin-K | logwin-K | oneref-I (default complete)")
    rec.add_argument(
        "--size", type=int, help="224 or 512; default: the size the checkpoint was trained at (512 for .pth / HF)"
    )
    rec.add_argument(
        "--gt",
        help="gt.json with the true cameras (per image: name, cam2world, K) to compare against; default: "
        "IMAGES/gt.json when one folder with such a file is given",
    )
    rec.add_argument("--iters", type=_int_at_least(1), default=14, help="global-alignment iterations (default 14)")
    rec.add_argument(
        "--pair-dtype",
        choices=["fp32", "fp16"],
        default="fp32",
        help="precision the pair predictions are held in until alignment (fp16: half their memory)",
    )
    rec.add_argument(
        "--align-stride",
        type=_stride,
        default="auto",
        help="global alignment iterates on every K-th pixel, then fits all (K=2: ~4x less memory and time); "
        "auto (default): 1 up to about 40 images of 224 x 224, else 2",
    )
    rec.add_argument(
        "--cache",
        metavar="DIR",
        help="write encodings and pair predictions to DIR as they are made; a killed run resumes from them",
    )
    rec.add_argument(
        "--min-conf",
        type=_finite_float,
        help="confidence threshold for exported points (default: 3, or the median confidence where that is lower)",
    )
    rec.add_argument("--device", type=_device, default="cpu", help="cpu | cuda | cuda:N | mps")
    rec.add_argument(
        "--dtype",
        choices=["fp32", "bf16", "fp16"],
        default="fp32",
        help="precision of the transformers (weights cast once); heads and refiner stay fp32",
    )
    rec.add_argument(
        "--half-heads",
        action="store_true",
        help="with --dtype bf16/fp16: run both branches' heads and the refiner in it too (faster)",
    )
    rec.add_argument(
        "--batch-size",
        type=_int_at_least(1),
        default=2,
        help="pairs decoded at once, and images per batch of the encoders (default 2)",
    )
    rec.add_argument(
        "--depth-photo-size",
        action="store_true",
        help="write depth PNGs on the original photos' pixel grid (default: the network's; cameras.json maps both)",
    )
    rec.add_argument("--quiet", action="store_true", help="no progress bars")
    rec.set_defaults(func=_cmd_reconstruct)

    syn = sub.add_parser("synth", help="render a synthetic dataset with exact ground truth")
    syn.add_argument("--out", required=True, help="output folder (written whole when done, or not at all)")
    syn.add_argument("--overwrite", action="store_true", help="replace a non-empty --out (whole)")
    syn.add_argument("--scenes", type=int, default=10, help="number of scenes (default 10)")
    syn.add_argument("--views", type=int, default=8, help="views per scene (default 8)")
    syn.add_argument(
        "--kind", choices=["indoor", "object", "outdoor", "mixed"], default="indoor", help="scene kind (default indoor)"
    )
    syn.add_argument("--seed", type=int, default=0, help="seed of the first scene; scene k uses seed + k (default 0)")
    syn.add_argument(
        "--split",
        choices=["train", "eval", "examples"],
        default="train",
        help="seed range the seeds must lie in (mono3r.data.splits; default train)",
    )
    syn.add_argument(
        "--vary-difficulty", action="store_true", help="draw each scene's texture mix, lighting etc. from its seed"
    )
    syn.add_argument(
        "--texture-mix",
        metavar="NAME",
        help="every scene's mix of surface textures: balanced, textureless, repetitive or rich (a hard-surface "
        "training set, e.g.); lighting etc. as --vary-difficulty draws them or default",
    )
    syn.add_argument(
        "--trajectory",
        metavar="NAME",
        help="every scene's camera path: orbit, video, pairs or pan (default: each kind's own; pan: one "
        "centre, the camera turned in place, pairs with pure rotation)",
    )
    syn.add_argument(
        "--baseline",
        type=float,
        metavar="B",
        help="with --trajectory pairs or pan: how far the cameras are apart, as a fraction of the scene's scale "
        "(pairs: default 0.1; pan: default 0, pure rotation, B > 0 moves each turned camera by B)",
    )
    syn.add_argument("--height", type=int, default=224, help="image height in pixels (default 224)")
    syn.add_argument("--width", type=int, default=224, help="image width in pixels (default 224)")
    syn.add_argument("--quiet", action="store_true", help="no progress bar")
    syn.set_defaults(func=_cmd_synth)

    ev = sub.add_parser("eval", help="evaluate on a benchmark (paper metrics, per-sequence JSON, summary table)")
    ev.add_argument(
        "--benchmark",
        required=True,
        choices=["synthetic", "synthetic-heldout", "7scenes", "nrgbd", "dtu", "eth3d", "tnt"],
        help="which benchmark (synthetic and synthetic-heldout need no --root; synthetic-heldout: 36 fixed "
        "sequences of 10 views from the evaluation seeds, a third dominated by textureless or repetitive surfaces)",
    )
    ev.add_argument("--root", help="dataset root (not needed for synthetic)")
    ev.add_argument("--checkpoint", default="mono3r-mini", help="model to evaluate (default: the shipped mono3r-mini)")
    ev.add_argument("--mono", help="MoGe model.pt (with a DUSt3R checkpoint)")
    ev.add_argument(
        "--baseline",
        action="append",
        help="repeatable: a checkpoint to score beside the model (e.g. dust3r-mini, its fair pairwise-only "
        "baseline; the Δ row is taken against the first), 'dust3r' (the same weights, refinement off) or 'none'; "
        "default: dust3r",
    )
    ev.add_argument(
        "--methods", action="append", choices=["colmap"], help="classical methods to add (repeatable): colmap"
    )
    ev.add_argument("--out", required=True, help="results folder (resumable: finished sequences are kept)")
    ev.add_argument("--frames", type=_int_at_least(2), default=10, help="frames per sequence (default 10)")
    ev.add_argument("--seed", type=int, default=0, help="seed of the frame sampling (default 0)")
    ev.add_argument("--size", type=int, default=224, help="image size (default 224)")
    ev.add_argument("--iters", type=_int_at_least(1), default=14, help="global-alignment iterations (default 14)")
    ev.add_argument(
        "--limit", "--max-sequences", dest="max_sequences", type=_int_at_least(1), help="only the first K sequences"
    )
    ev.add_argument(
        "--shard",
        type=_shard,
        metavar="I/N",
        help="compute only sequences I, I+N, I+2N, ... (0 <= I < N), so N processes or machines sharing --out "
        "split the benchmark; a last run without --shard writes the whole table from their files",
    )
    ev.add_argument("--pose", choices=["align", "pnp"], default="align", help="cameras from alignment or PnP")
    ev.add_argument("--quiet", action="store_true", help="no progress bars")
    ev.set_defaults(func=_cmd_eval)

    tr = sub.add_parser(
        "train",
        help="train a stage of Mono3R: pairwise (DUSt3R), monocular (MoGe) or mono3r (the paper's refinement); "
        "croco: cross-view completion pretraining for the pairwise stage",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    tr.add_argument(
        "--stage",
        choices=["croco", "pairwise", "monocular", "mono3r"],
        required=True,
        help="what to train (croco: the pairwise network's encoder and first decoder pretrained by cross-view "
        "completion; a pairwise run then starts from it with --init)",
    )
    tr.add_argument(
        "--data", required=True, action="append", help="dataset root, optionally DIR:WEIGHT; repeat to mix datasets"
    )
    tr.add_argument(
        "--dataset",
        default="synthetic",
        choices=["synthetic", "co3d", "scannetpp", "arkitscenes", "blendedmvs", "megadepth", "waymo", "staticthings3d"],
        help="layout of every --data root",
    )
    tr.add_argument("--out", required=True, help="run folder: state, model, log, curves")
    tr.add_argument(
        "--init",
        help="start from this checkpoint (pairwise: DUSt3R to fine-tune; monocular: MoGe; mono3r: Mono3R) "
        "or, for pairwise/monocular, from the weights of a run's state.safetensors; "
        "default: random init for pairwise/monocular",
    )
    tr.add_argument(
        "--pairwise",
        help="mono3r stage: trained pairwise checkpoint (DPT head) or pairwise state.safetensors; "
        "with --init: replaces its pairwise branch",
    )
    tr.add_argument(
        "--monocular",
        help="mono3r stage: trained MoGe checkpoint or monocular state.safetensors (frozen); "
        "with --init: replaces its monocular branch",
    )
    tr.add_argument("--refine-iters", type=_int_at_least(1), default=2, help="mono3r: refinement iterations N")
    tr.add_argument(
        "--refiner-width",
        type=_positive_float,
        default=1.0,
        help="mono3r: a new refiner's condition-encoder, point-encoder and head widths as a multiple of the "
        "defaults (96, 64, 128), for capacity ablations",
    )
    tr.add_argument(
        "--refiner-anchor",
        choices=("none", "sim3"),  # models.refine.ANCHORS (not imported here: it pulls in torch)
        help="mono3r: 'sim3' maps every refined iterate back onto P^0 by its best similarity, so refinement "
        "reshapes a view without moving, turning or rescaling it within the pair (ours; 'none': the paper). "
        "Default: the --init model's choice, 'none' for a new refiner",
    )
    tr.add_argument(
        "--match-weight",
        type=_non_negative_float,
        default=0.0,
        help="pairwise: weight of a cross-attention correspondence loss (each decoder block's attention of a "
        "token on the other view's token it sees, from the ground truth; 0: DUSt3R's loss alone)",
    )
    tr.add_argument(
        "--backbone-depth",
        type=_int_at_least(1),
        default=None,
        help="monocular: grow the backbone to D >= its depth blocks (the mini one has 6): new blocks that "
        "start as the identity follow the trained ones, the last first (mono3r.train.grow); default: as given",
    )
    tr.add_argument(
        "--new-blocks-lr-mult",
        type=_positive_float,
        default=1.0,
        help="monocular with --backbone-depth: the new blocks' learning rate as a multiple of --lr",
    )
    tr.add_argument(
        "--num-tokens",
        type=_int_at_least(1),
        nargs=2,
        metavar=("LO", "HI"),
        help="monocular: draw each step's token count uniformly from [LO, HI] (the image resized to it, the "
        "outputs back to the image's size), as MoGe trains with (1200, 2500); default: one token per 14 x 14 "
        "pixels (256 at 224 x 224)",
    )
    tr.add_argument(
        "--mask-ratio",
        type=_open_unit_float,
        default=0.9,
        help="croco: share of view 1's patches hidden from the encoder (CroCo's 0.9)",
    )
    tr.add_argument(
        "--turn-pairs",
        type=_unit_float,
        default=0.0,
        help="pairwise: share of pairs whose view 2 is replaced by view 1 seen by its camera turned in "
        "place (pan up to 35, tilt 15, roll 5 deg; a homography with exact ground truth and no "
        "parallax, mono3r.data.turned); 0: the data's pairs alone",
    )
    tr.add_argument(
        "--flip-prob",
        type=_unit_float,
        default=0.0,
        help="monocular: mirror each training image left-right with this probability (image, points and "
        "mask together; 0: never, as the shipped branch trained)",
    )
    tr.add_argument(
        "--local-loss-weight",
        type=_non_negative_float,
        default=0.0,
        help="monocular: weight of MoGe's multi-scale local points loss (per image patch of a 4 x 4 and an "
        "8 x 8 grid, its own scale and 3D shift; 0: the global and mask terms alone, as the shipped branch)",
    )
    tr.add_argument(
        "--train-decoder-blocks",
        type=_int_at_least(0),
        default=None,
        help="last K decoder blocks of each view trained (0: none). mono3r default 2; pairwise with --init: "
        "fine-tune K blocks + heads (default without --init: the whole network)",
    )
    tr.add_argument(
        "--trainable",
        choices=["paper", "heads-refiner", "refiner"],
        default="paper",
        help="mono3r: K decoder blocks + heads + refiner (paper), heads + refiner (Opt.1), refiner only (Opt.2)",
    )
    tr.add_argument(
        "--fusion",
        choices=["refine", "input", "decoder"],
        default="refine",
        help="mono3r: how monocular cues enter: the paper's refinement, or its ablation Variant 1 (mono pointmap "
        "as 3 more input channels; encoder, decoder and heads trained) or Variant 2 (mono features fused at "
        "decoder blocks 0, L/3, 2L/3, L-1; decoder and heads trained)",
    )
    tr.add_argument("--steps", type=_int_at_least(1), default=1000, help="optimizer steps in all")
    tr.add_argument("--batch-size", type=_int_at_least(1), default=8, help="pairs per step and rank")
    tr.add_argument("--lr", type=float, default=3e-4, help="peak learning rate (AdamW)")
    tr.add_argument("--warmup", type=_int_at_least(1), default=100, help="linear warmup steps before the cosine")
    tr.add_argument(
        "--refiner-lr-mult",
        type=_positive_float,
        default=1.0,
        help="mono3r: the refiner's learning rate as a multiple of --lr (it starts from scratch)",
    )
    tr.add_argument("--weight-decay", type=float, default=0.05, help="AdamW weight decay (not on norms/biases)")
    tr.add_argument("--epoch-size", type=_int_at_least(1), help="pairs per epoch over the mix (default: all)")
    tr.add_argument("--size", type=int, default=224, help="training crop (square, pixels)")
    tr.add_argument(
        "--overlap",
        type=_unit_float,
        nargs=2,
        default=[0.1, 1.0],
        metavar=("LO", "HI"),
        help="synthetic data: pairs whose co-visible share of view 1 lies in [LO, HI] (e.g. 0.5 1 for narrow "
        "baselines first)",
    )
    tr.add_argument("--save-every", type=_int_at_least(1), default=200, help="steps between checkpoints")
    tr.add_argument("--log-every", type=_int_at_least(1), default=10, help="steps between log records")
    tr.add_argument("--time-budget", type=float, help="seconds; stop cleanly with a checkpoint when exceeded")
    tr.add_argument("--workers", type=_int_at_least(0), default=0, help="data-loader worker processes")
    tr.add_argument("--seed", type=int, default=0, help="seed of data order, crops and init")
    tr.add_argument(
        "--device", type=_device, default="cpu", help="cpu | cuda (cuda:LOCAL_RANK under torchrun) | cuda:N"
    )
    tr.add_argument(
        "--precision", choices=["auto", "fp32", "bf16"], default="auto", help="auto: bf16 autocast where native"
    )
    tr.add_argument("--no-resume", action="store_true", help="start over even if OUT has a training state")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(func=_cmd_train)

    vw = sub.add_parser("view", help="open a reconstruction (output folder or scene.npz) in the browser viewer")
    vw.add_argument("path", help="a reconstruct output folder or its scene.npz")
    vw.add_argument("--rebuild", action="store_true", help="regenerate viewer.html from scene.npz")
    vw.add_argument("--no-browser", action="store_true", help="only write the HTML file")
    vw.set_defaults(func=_cmd_view)

    dm = sub.add_parser("demo", help="a local browser page: drop photos, get the 3D result (needs mono3r[demo])")
    dm.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1: this machine)")
    dm.add_argument("--port", type=_int_at_least(1), default=7860, help="port (default 7860)")
    dm.add_argument("--no-browser", action="store_true", help="do not open a browser tab")
    dm.set_defaults(func=_cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    parser.add_argument("--debug", action="store_true", help="show the full traceback of an unexpected error")
    parser.add_argument(
        "--allow-nonfinite", action="store_true", help="load checkpoints with NaN/inf weights (for forensics)"
    )
    args = parser.parse_args(argv)
    try:
        from .checkpoints.state_dict import allow_nonfinite_weights

        with allow_nonfinite_weights(args.allow_nonfinite):
            return args.func(args)
    except (ValueError, OSError, MemoryError) as e:
        # Our loaders raise ValueError subclasses whose message names the file and the problem.
        if args.debug:
            raise
        print(f"mono3r {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"mono3r {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # anything unanticipated: short and reportable, traceback with --debug
        if args.debug:
            raise
        print(
            f"mono3r {args.command}: unexpected {type(e).__name__}: {str(e)[:300]}\n"
            "  this is a bug in mono3r: please report it with the command and the output of --debug",
            file=sys.stderr,
        )
        return 2
    finally:
        _close_process_group()


def _close_process_group() -> None:
    """Destroy a torchrun launch's process group if this process still holds one, so that it
    does not exit with open connections (gloo may abort at shutdown then)."""
    dist = sys.modules.get("torch.distributed")  # never imported here just to check
    if dist is not None and dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


if __name__ == "__main__":
    sys.exit(main())
