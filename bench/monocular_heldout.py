"""A monocular branch alone on held-out synthetic scenes: depth AbsRel after per-image scale and
shift, and sky IoU (Mono3R-mini's monocular targets: <= 0.12, >= 0.95).

    python bench/monocular_heldout.py MODEL [MODEL ...] [--scenes 48] [--seen 6] [--threads 2] \
        [--json out.jsonl] [--worst K] [--tokens N [N ...]]

``MODEL``: a monocular run's ``state.safetensors`` (the mini architecture), a MoGe checkpoint,
or ``mono3r-mini`` (the shipped model's monocular branch). Held-out scenes are the first
``--scenes`` 4-view scenes of the eval split (:func:`mono3r.eval.heldout.heldout_scenes`);
the figures on their first 6 and 12 are printed too, since the first 6 hold the hardest scenes
and earlier runs were compared on them, and the AbsRel of each scene kind (indoor, object,
outdoor) over all of them. Beside the targets' AbsRel, whose scale and shift are a
least-squares fit in depth, the 48 scenes' AbsRel after the fit weighted by ``1 / d*``
(``heldout48_absrel_relative_fit``; :func:`mono3r.eval.heldout.scale_shift_absrel`) shows how much
of the error is the fit's, on views that look at a surface centimetres away; ``--worst K`` prints
the K views of highest AbsRel with both figures and how near their depth is. ``--seen K`` also
scores the first K training scenes from new viewpoints: the gap is what was learnt only for the scenes seen.
``--tokens N`` runs the branch with N tokens (the image resized to them, MoGe's resolution knob)
instead of the pipeline's one per 14 x 14 pixels (256 at 224 x 224). Several counts score their
average (:class:`TokenEnsemble`): a test-time measurement, not what the pipeline runs.
``--flip`` scores the branch on the mirrored images (outputs mirrored back). Pinhole geometry is
mirror-symmetric, so a gap means the branch relies on cues that are not, such as a layout the
scenes share. ``--light X Y Z`` renders the held-out scenes lit from another world direction
than the one every scene is lit from (:data:`mono3r.data.synthetic.LIGHT_DIR`).
"""

from __future__ import annotations

import json
import math

import numpy as np
import torch
from common import heldout_models_cli

from mono3r.checkpoints.state_dict import atomic_write
from mono3r.eval.heldout import KINDS, evaluate_monocular, predict_monocular, scale_shift_fit
from mono3r.geometry.pointmaps import mirror_points
from mono3r.models import Mono3R
from mono3r.models.monocular import MonocularOutput
from mono3r.train.stages import stage_weights


def _r(x: float):
    return None if math.isnan(x) else round(x, 4)  # no sky in any view: no IoU (JSON has no NaN)


class TokenEnsemble:
    """A MoGe-architecture ``model`` run at each of ``counts`` tokens, called as the model is
    (``(image (B,3,H,W) in [0, 1], num_tokens)``; the count given is ignored). Per image, the depth
    (z) at every later count is fitted to the first count's by scale and shift (least squares over
    pixels finite in both), and the fitted depths are averaged; the mask is the mean of the
    masks. ``points`` keeps the first count's x and y: only depth and mask are scored."""

    def __init__(self, model, counts: list[int]):
        self.model, self.counts = model, counts

    def __call__(self, image: torch.Tensor, num_tokens: int) -> MonocularOutput:
        outs = [self.model(image, n) for n in self.counts]
        ref = outs[0].points[..., 2].double().numpy()
        total = ref.copy()
        for o in outs[1:]:
            z = o.points[..., 2].double().numpy()
            for b in range(len(z)):
                scale, shift = scale_shift_fit(z[b], ref[b], np.isfinite(z[b]) & np.isfinite(ref[b]))
                total[b] += scale * z[b] + shift
        points = outs[0].points.clone()
        points[..., 2] = torch.from_numpy(total / len(outs)).to(points.dtype)
        mask = torch.stack([o.mask for o in outs]).mean(0)
        return MonocularOutput(points=points, mask=mask, feature=outs[0].feature)


class Flipped:
    """``model`` on left-right mirrored images, its outputs mirrored back; called as the model is."""

    def __init__(self, model):
        self.model = model

    def __call__(self, image: torch.Tensor, num_tokens: int) -> MonocularOutput:
        o = self.model(image.flip(-1), num_tokens)
        return MonocularOutput(points=mirror_points(o.points), mask=o.mask.flip(-1), feature=o.feature.flip(-1))


def _pooled(parts: list[dict]) -> dict:
    """:func:`evaluate_monocular` of consecutive scene groups as one result over all their views
    (each mean weighted by the views it averages), so no scene is scored twice."""
    views = sum(p["views"] for p in parts)
    sky = [p for p in parts if p["views_with_sky"]]
    n_sky = sum(p["views_with_sky"] for p in sky)
    return {
        "absrel": sum(p["absrel"] * p["views"] for p in parts) / views,
        "absrel_relative_fit": sum(p["absrel_relative_fit"] * p["views"] for p in parts) / views,
        "sky_iou": sum(p["sky_iou"] * p["views_with_sky"] for p in sky) / n_sky if n_sky else float("nan"),
        "views": views,
        "views_with_sky": n_sky,
    }


def _extra_args(p) -> None:
    p.add_argument(
        "--tokens",
        type=int,
        nargs="+",
        help="tokens per image (default: one per 14 x 14 pixels, as the pipeline); several: their average",
    )
    p.add_argument("--flip", action="store_true", help="score the branch on left-right mirrored images")
    p.add_argument("--worst", type=int, default=0, help="also print the K held-out views of highest AbsRel")
    p.add_argument(
        "--figure",
        help="PNG of the --worst views, a row each: image, true depth, fitted prediction (both on the "
        "truth's 1st-99th percentile range), AbsRel per pixel (black 0, white >= 1); one MODEL only",
    )


def _worst_figure(model, held, worst: list[dict], path: str, num_tokens: int | None) -> None:
    """Draw :func:`_worst_views`' views (the targets' least-squares depth fit) into ``path``."""
    import PIL.Image

    rows = []
    for w in worst:
        v = held[w["scene"]][w["view"]]
        pred = predict_monocular(model, [v], num_tokens).points[0, ..., 2].numpy().astype(np.float64)
        g, ok = v.depth.astype(np.float64), v.valid
        a, b = scale_shift_fit(pred, g, ok)
        fit = a * pred + b
        lo, hi = np.percentile(g[ok], [1, 99])
        err = np.where(ok, np.abs(fit - g) / np.where(ok, g, 1), 0)
        gray = [np.clip((d - lo) / max(hi - lo, 1e-9), 0, 1) for d in (np.where(ok, g, hi), fit)] + [np.clip(err, 0, 1)]
        panels = [np.repeat((x[..., None] * 255).astype(np.uint8), 3, -1) for x in gray]
        rows.append(np.concatenate([v.image, *panels], 1))
    atomic_write(path, lambda tmp: PIL.Image.fromarray(np.concatenate(rows, 0)).save(tmp, format="PNG"))


def _worst_views(per_scene: list[dict], held, k: int) -> list[dict]:
    """The ``k`` held-out views of highest AbsRel, each with both fits' AbsRel and how near its
    true depth is (median, share of valid pixels nearer than 0.3 scene units)."""
    rows = []
    for s, (r, views) in enumerate(zip(per_scene, held)):
        for v, (e, e_rel) in enumerate(zip(r["absrel_per_view"], r["absrel_relative_fit_per_view"])):
            d = views[v].depth[views[v].valid]
            rows.append(
                {
                    "scene": s,
                    "kind": views[0].meta["kind"],
                    "view": v,
                    "absrel": _r(e),
                    "absrel_relative_fit": _r(e_rel),
                    "depth_median": _r(float(np.median(d))),
                    "share_nearer_0.3": _r(float(np.mean(d < 0.3))),
                }
            )
    return sorted(rows, key=lambda x: -x["absrel"])[:k]


def load(name: str):
    if name == "mono3r-mini":
        return Mono3R.pretrained().monocular
    return stage_weights(name, "monocular")


def main() -> None:
    a, held, seen = heldout_models_cli(__doc__, default_scenes=48, extra=_extra_args)
    if a.figure and (len(a.models) != 1 or a.worst < 1):
        raise SystemExit("--figure draws the --worst K (K >= 1) views of a single MODEL")
    for name in a.models:
        model = load(name).eval()
        rec = {"model": name} | ({"tokens": a.tokens} if a.tokens else {}) | ({"light": a.light} if a.light else {})
        if a.tokens and len(a.tokens) > 1:
            model = TokenEnsemble(model, a.tokens)
        if a.flip:
            rec["flipped"] = True
            model = Flipped(model)
        tokens = a.tokens[0] if a.tokens else None
        per_scene = [evaluate_monocular(model, [scene], tokens) for scene in held]
        for n in sorted({min(6, a.scenes), min(12, a.scenes), a.scenes}):
            r = _pooled(per_scene[:n])
            rec[f"heldout{n}"], rec[f"heldout{n}_sky_iou"] = _r(r["absrel"]), _r(r["sky_iou"])
        rec[f"heldout{a.scenes}_views_with_sky"] = r["views_with_sky"]  # of 4 per scene: what the IoU averages
        rec[f"heldout{a.scenes}_absrel_relative_fit"] = _r(r["absrel_relative_fit"])
        kinds = [scene[0].meta["kind"] for scene in held]
        rec[f"heldout{a.scenes}_absrel_by_kind"] = {
            kind: _r(_pooled([r for r, k in zip(per_scene, kinds) if k == kind])["absrel"])
            for kind in KINDS
            if kind in kinds
        }
        if seen:
            r = evaluate_monocular(model, seen, tokens)
            rec[f"seen{a.seen}"], rec[f"seen{a.seen}_sky_iou"] = _r(r["absrel"]), _r(r["sky_iou"])
        print(json.dumps(rec))
        worst = _worst_views(per_scene, held, a.worst)
        for w in worst:
            print(json.dumps(w))
        if a.figure:
            _worst_figure(model, held, worst, a.figure, tokens)
        if a.json:
            with open(a.json, "a") as f:
                f.write(json.dumps(rec) + "\n")


if __name__ == "__main__":
    main()
