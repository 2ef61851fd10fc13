"""Loss curves as a PNG, drawn with Pillow (no plotting dependency)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import PIL.Image
import PIL.ImageDraw

from ..checkpoints.state_dict import atomic_write

COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189)]
SKIP = {"step", "lr", "grad_norm", "epoch", "time_s"}


def _smooth(y: np.ndarray, k: int) -> np.ndarray:
    if k <= 1 or len(y) < k:
        return y
    c = np.cumsum(np.insert(y, 0, 0.0))
    head = c[1:k] / np.arange(1, k)
    return np.concatenate([head, (c[k:] - c[:-k]) / k])


def plot_curves(history: list[dict], path, title: str = "", size=(900, 520)) -> Path:
    """Every numeric series of ``history`` (records with ``step``) against the step, log-scale
    y, smoothed over ~2 % of the run; the raw values faintly behind."""
    w, h = size
    left, right, top, bottom = 70, 20, 30, 45
    img = PIL.Image.new("RGB", size, "white")
    d = PIL.ImageDraw.Draw(img)
    steps = np.array([r["step"] for r in history], dtype=np.float64)
    keys = [k for k in history[0] if k not in SKIP and isinstance(history[0][k], (int, float))]
    series = {k: np.array([r.get(k, np.nan) for r in history], dtype=np.float64) for k in keys}
    vals = np.concatenate([v[np.isfinite(v) & (v > 0)] for v in series.values()] or [np.ones(1)])
    lo, hi = (math.log10(vals.min()), math.log10(vals.max())) if vals.size else (0.0, 1.0)
    if hi - lo < 1e-6:
        lo, hi = lo - 0.5, hi + 0.5
    x0, x1 = steps.min(), max(steps.max(), steps.min() + 1)

    def px(s, v):
        x = left + (s - x0) / (x1 - x0) * (w - left - right)
        y = top + (hi - np.log10(np.clip(v, 10**lo, None))) / (hi - lo) * (h - top - bottom)
        return x, y

    d.rectangle([left, top, w - right, h - bottom], outline="black")
    for e in range(math.floor(lo), math.ceil(hi) + 1):
        if lo <= e <= hi:
            _, y = px(x0, 10.0**e)
            d.line([left, y, w - right, y], fill=(220, 220, 220))
            d.text((5, y - 6), f"1e{e}", fill="black")
    for frac in (0, 0.25, 0.5, 0.75, 1):
        s = x0 + frac * (x1 - x0)
        x, _ = px(s, 10**lo)
        d.text((x - 12, h - bottom + 5), f"{int(s)}", fill="black")
    d.text((w // 2 - 15, h - 20), "step", fill="black")
    d.text((left, 8), title, fill="black")
    k = max(1, len(steps) // 50)
    for i, (name, v) in enumerate(series.items()):
        col = COLOURS[i % len(COLOURS)]
        ok = np.isfinite(v) & (v > 0)
        if ok.sum() < 2:
            continue
        faint = tuple(int(c + (255 - c) * 0.75) for c in col)
        d.line([px(s, y) for s, y in zip(steps[ok], v[ok])], fill=faint, width=1)
        d.line([px(s, y) for s, y in zip(steps[ok], _smooth(v[ok], k))], fill=col, width=2)
        d.text((w - right - 150, top + 8 + 14 * i), name, fill=col)
    return atomic_write(path, lambda t: img.save(t, format="PNG"))
