"""The viewer in a real browser: headless Chromium (Debian's ``chromium``) renders viewer.html of a
synthetic room, and pixel checks say whether people would see what they should.

    python bench/viewer_check.py [--out DIR] [--chromium PATH]

The room comes with exact geometry, expressed in its first camera's frame as a DUSt3R-style
reconstruction is; its floor points are painted red, everything else keeps its colour. Checks:
points cover the canvas; the floor is at the bottom (red rows below the rest); the frustums are
visible; ``#view=K`` looks through camera K (the picture correlates with K's photo more than
with another camera's). Prints one line per check and exits 1 if one fails.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import PIL.Image

from mono3r.data.splits import EVAL
from mono3r.data.synthetic import render_scene
from mono3r.io.scene import Scene
from mono3r.io.viewer import write_viewer

W, H = 1000, 760
FRUSTUM_RGB = np.array([255, 140, 26])
BACKGROUND_RGB = np.array([30, 31, 34])


def room_scene(n_views: int = 6, size: int = 160) -> Scene:
    """A rendered room as a reconstruction in its first camera's frame, its floor painted red."""
    views = render_scene("indoor", n_views, (size, size), seed=EVAL.start + 7)
    w2c0 = np.linalg.inv(views[0].cam2world)
    pts, floor = [], []
    for v in views:
        vv, uu = np.mgrid[0:size, 0:size]
        rays = np.stack([(uu + 0.5 - v.K[0, 2]) / v.K[0, 0], (vv + 0.5 - v.K[1, 2]) / v.K[1, 1], np.ones_like(uu)], -1)
        cam = rays * v.depth[..., None]
        world = cam @ v.cam2world[:3, :3].T + v.cam2world[:3, 3]
        floor.append((world[..., 2] < 0.05) & v.valid)  # synthetic worlds are z up, floor at z = 0
        pts.append(world @ w2c0[:3, :3].T + w2c0[:3, 3])
    floor = np.stack(floor)
    painted = np.stack([v.image for v in views])
    painted[floor] = [230, 20, 20]
    scene = Scene(
        names=[f"view{k}.png" for k in range(n_views)],
        images=painted,
        pts3d=np.stack(pts).astype(np.float32),
        depth=np.stack([v.depth for v in views]),
        conf=np.where(np.stack([v.valid for v in views]), 5.0, 0.5).astype(np.float32),
        mask=np.stack([v.valid for v in views]),
        cam2world=np.stack([w2c0 @ v.cam2world for v in views]),
        K=np.stack([v.K for v in views]),
        info={"min_conf": 1.5},
    )
    return scene


def screenshot(chromium: str, page: Path, out: Path, fragment: str = "") -> np.ndarray:
    cmd = [
        chromium,
        "--headless=new",
        "--no-sandbox",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--hide-scrollbars",
        f"--window-size={W},{H}",
        "--virtual-time-budget=8000",
        f"--screenshot={out}",
        page.resolve().as_uri() + fragment,
    ]
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    return np.asarray(PIL.Image.open(out).convert("RGB")).astype(np.int64)


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum() + 1e-12))


def _gray(img: np.ndarray, size=(64, 48)) -> np.ndarray:
    return np.asarray(PIL.Image.fromarray(img.astype(np.uint8)).convert("L").resize(size), dtype=np.float64)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", help="keep the page and screenshots here (default: a temporary folder)")
    p.add_argument("--chromium", default=shutil.which("chromium") or "chromium", help="browser binary")
    a = p.parse_args()
    out = Path(a.out or tempfile.mkdtemp(prefix="viewer_check_"))
    out.mkdir(parents=True, exist_ok=True)
    scene = room_scene()
    page = write_viewer(scene, out / "viewer.html")
    shot = screenshot(a.chromium, page, out / "overview.png")
    panel = np.zeros(shot.shape[:2], bool)
    panel[:260, :330] = True  # the control panel's corner
    drawn = (np.abs(shot - BACKGROUND_RGB).sum(-1) > 30) & ~panel
    red = (shot[..., 0] > 150) & (shot[..., 1] < 90) & (shot[..., 2] < 90) & ~panel
    orange = (np.abs(shot - FRUSTUM_RGB).sum(-1) < 60) & ~panel
    rows = np.arange(H)[:, None].repeat(W, 1)
    others = drawn & ~red & ~orange
    checks = [
        ("points cover the canvas", drawn.mean() > 0.15, f"{100 * drawn.mean():.0f} % of the pixels drawn"),
        (
            "the floor is at the bottom",
            red.any() and others.any() and rows[red].mean() > rows[others].mean() + 40,
            f"mean row of floor pixels {rows[red].mean():.0f}, of the rest {rows[others].mean():.0f}",
        ),
        ("the frustums are visible", orange.sum() > 200, f"{orange.sum()} frustum-coloured pixels"),
    ]
    k, other = 2, 5
    through = screenshot(a.chromium, page, out / f"view{k}.png", f"#view={k}")
    # The page's vertical field of view is the camera's: its (square) photo spans the middle H
    # columns. Compared below the control panel, against what was drawn (floor painted).
    x0 = (W - H) // 2
    top = 260 * 160 // H

    def picture(img):
        return _gray(img[top:, :], (48, 40))

    frame = through[260:, x0 : x0 + H]
    mine = _corr(_gray(frame, (48, 40)), picture(scene.images[k]))
    theirs = _corr(_gray(frame, (48, 40)), picture(scene.images[other]))
    checks.append(
        (
            "#view=K looks through camera K",
            mine > 0.5 and mine > theirs + 0.1,
            f"correlation with view {k}'s photo {mine:.2f}, with view {other}'s {theirs:.2f}",
        )
    )
    for name, ok, detail in checks:
        print(f"{'PASS' if ok else 'FAIL'}  {name}: {detail}")
    print(f"screenshots in {out}")
    return 0 if all(ok for _, ok, _ in checks) else 1


if __name__ == "__main__":
    sys.exit(main())
