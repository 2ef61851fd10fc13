"""Exports of a :class:`~mono3r.io.scene.Scene`: PLY, GLB, COLMAP (text and binary), depth and
confidence PNGs, cameras JSON. Every file is written atomically (temp file + rename)."""

from __future__ import annotations

import json
import struct
import warnings
from pathlib import Path

import numpy as np
import PIL.Image

from ..checkpoints.state_dict import atomic_write
from .colmap import w2c_quaternion, write_cameras_bin, write_images_bin
from .scene import Scene
from .viewer import write_viewer


def _points(scene: Scene, max_points: int | None = None, seed: int = 0, in_front: bool = False):
    """Masked world points ``(N, 3)``, colours ``(N, 3)`` uint8, and their (view, row, col);
    with ``in_front`` only those with positive depth in the camera that observed them."""
    keep = scene.mask & (scene.depth > 0) if in_front else scene.mask
    v, r, c = np.nonzero(keep)
    if max_points is not None and len(v) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(v), max_points, replace=False))
        v, r, c = v[keep], r[keep], c[keep]
    return scene.pts3d[v, r, c].astype(np.float32), scene.images[v, r, c], (v, r, c)


def write_ply(scene: Scene, path) -> Path:
    """Binary little-endian PLY: float x, y, z; uchar red, green, blue; float confidence."""
    xyz, rgb, (v, r, c) = _points(scene)
    conf = scene.conf[v, r, c].astype(np.float32)
    rec = np.empty(
        len(xyz),
        dtype=[
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("red", "u1"),
            ("green", "u1"),
            ("blue", "u1"),
            ("confidence", "<f4"),
        ],
    )
    rec["x"], rec["y"], rec["z"] = xyz.T
    rec["red"], rec["green"], rec["blue"] = rgb.T
    rec["confidence"] = conf
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment mono3r point cloud (world frame, OpenCV cameras)\n"
        f"element vertex {len(rec)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty float confidence\nend_header\n"
    )

    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(rec.tobytes())

    return atomic_write(path, write)


def frustum_mesh(c2w: np.ndarray, K: np.ndarray, w: int, h: int, size: float):
    """A camera pyramid (apex at the centre, base at depth ``size``) as vertices and faces."""
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float64)
    rays = np.concatenate([(corners - K[:2, 2]) / np.diag(K)[:2], np.ones((4, 1))], axis=1) * size
    verts = np.concatenate([np.zeros((1, 3)), rays]) @ c2w[:3, :3].T + c2w[:3, 3]
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])
    return verts, faces


def _trimesh_scene(scene: Scene, max_points: int):
    """The coloured point cloud and one frustum mesh per camera, as a trimesh scene."""
    import trimesh

    xyz, rgb, _ = _points(scene, max_points)
    tscene = trimesh.Scene()
    if len(xyz):  # no pixel above the confidence threshold: cameras only (glTF has no empty clouds)
        colors = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], 1)
        tscene.add_geometry(trimesh.PointCloud(xyz, colors=colors), geom_name="points")
    centres = scene.cam2world[:, :3, 3]
    spread = xyz if len(xyz) else centres
    extent = np.linalg.norm(spread.max(0) - spread.min(0)) if len(spread) > 1 else 1.0
    size = 0.05 * max(extent, 1e-6)
    h, w = scene.hw
    for k in range(scene.num_views):
        verts, faces = frustum_mesh(scene.cam2world[k], scene.K[k], w, h, size)
        mesh = trimesh.Trimesh(verts, faces, process=False)
        mesh.visual.vertex_colors = np.tile(np.array([[255, 64, 32, 255]], np.uint8), (len(verts), 1))
        tscene.add_geometry(mesh, geom_name=f"camera_{k:03d}")
    return tscene


def write_glb(scene: Scene, path, max_points: int = 500_000) -> Path:
    """GLB with the coloured point cloud and one frustum mesh per camera (trimesh)."""
    data = _trimesh_scene(scene, max_points).export(file_type="glb")
    return atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))


def write_colmap(scene: Scene, folder, max_points: int = 200_000, binary: bool = True, text: bool = True) -> Path:
    """A COLMAP sparse model: one PINHOLE camera per view in its original photo's pixels (the
    crop and resize undone, so the model matches the photo files), poses, and 3D points with a
    one-observation track each (the pixel they came from; points behind that camera, which
    COLMAP cannot project, are left out). Pixel centres at +0.5, as COLMAP."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    xyz, rgb, (v, r, c) = _points(scene, max_points, in_front=True)
    order = np.argsort(v, kind="stable")
    xyz, rgb, v, r, c = xyz[order], rgb[order], v[order], r[order], c[order]
    # In the original photos' pixels, so the model opens with the photos themselves.
    cams = []
    for k in range(scene.num_views):
        K = scene.photo_K(k)
        ph, pw = (int(x) for x in scene.photo_hw[k])
        cams.append((k + 1, "PINHOLE", pw, ph, [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]))
    images = []
    for k in range(scene.num_views):
        q, t = w2c_quaternion(scene.cam2world[k])
        sel = np.nonzero(v == k)[0]
        pts2d = scene.to_photo_pixels(k, np.stack([c[sel] + 0.5, r[sel] + 0.5], 1))
        images.append((k + 1, q, t, k + 1, scene.names[k], pts2d, sel + 1))
    point_idx = np.zeros(len(xyz), dtype=np.int64)
    for k in range(scene.num_views):
        sel = np.nonzero(v == k)[0]
        point_idx[sel] = np.arange(len(sel))
    spaced = [n for n in scene.names if any(ch.isspace() for ch in n)]
    if text and spaced:
        warnings.warn(
            f"COLMAP's text model cannot hold image names with spaces ({', '.join(spaced[:3])}): readers cut them "
            "at the first space in images.txt; the binary model (images.bin) has them whole",
            stacklevel=2,
        )
    if text:
        lines = ["# Camera list: CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
        lines += [
            f"{cid} {model} {cw} {ch} " + " ".join(f"{p:.10g}" for p in params) for cid, model, cw, ch, params in cams
        ]
        atomic_write(folder / "cameras.txt", lambda tmp: Path(tmp).write_text("\n".join(lines) + "\n"))
        lines = [
            "# Image list: IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME / POINTS2D[] as (X, Y, POINT3D_ID)"
        ]
        for iid, q, t, cid, name, pts2d, pids in images:
            lines.append(f"{iid} " + " ".join(f"{x:.12g}" for x in (*q, *t)) + f" {cid} {name}")
            lines.append(" ".join(f"{x:.6f} {y:.6f} {p}" for (x, y), p in zip(pts2d, pids)))
        atomic_write(folder / "images.txt", lambda tmp: Path(tmp).write_text("\n".join(lines) + "\n"))
        lines = ["# 3D point list: POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
        lines += [
            f"{i + 1} {p[0]:.7g} {p[1]:.7g} {p[2]:.7g} {col[0]} {col[1]} {col[2]} 0 {v[i] + 1} {point_idx[i]}"
            for i, (p, col) in enumerate(zip(xyz, rgb))
        ]
        atomic_write(folder / "points3D.txt", lambda tmp: Path(tmp).write_text("\n".join(lines) + "\n"))
    if binary:

        def points_bin(tmp):
            rec = np.empty(
                len(xyz),
                dtype=[
                    ("id", "<u8"),
                    ("xyz", "<f8", 3),
                    ("rgb", "u1", 3),
                    ("err", "<f8"),
                    ("len", "<u8"),
                    ("img", "<i4"),
                    ("p2d", "<i4"),
                ],
            )
            rec["id"] = np.arange(1, len(xyz) + 1)
            rec["xyz"], rec["rgb"], rec["err"], rec["len"] = xyz, rgb, 0.0, 1
            rec["img"], rec["p2d"] = v + 1, point_idx
            with open(tmp, "wb") as f:
                f.write(struct.pack("<Q", len(xyz)))
                f.write(rec.tobytes())

        write_cameras_bin(folder / "cameras.bin", cams)
        write_images_bin(folder / "images.bin", images)
        atomic_write(folder / "points3D.bin", points_bin)
    return folder


def colormap(x: np.ndarray) -> np.ndarray:
    """``x`` in [0, 1] -> ``(..., 3)`` uint8, a perceptually ordered blue-green-yellow ramp."""
    x = np.clip(x, 0, 1)[..., None]
    stops = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], np.float64)
    pos = x * (len(stops) - 1)
    lo = np.clip(np.floor(pos).astype(int), 0, len(stops) - 2)
    frac = pos - lo
    return (stops[lo[..., 0]] * (1 - frac) + stops[lo[..., 0] + 1] * frac).astype(np.uint8)


def _save_png(img: PIL.Image.Image, path) -> Path:
    return atomic_write(path, lambda tmp: img.save(tmp, format="PNG"))


def unique_stems(names: list[str]) -> list[str]:
    """One output stem per view, unique even for equal stems (``view.png`` + ``view.jpg`` ->
    ``view_png``, ``view_jpg``) and for the same file given twice (``a``, ``a_2``). Compared
    case-insensitively, so the files stay distinct on case-insensitive file systems too."""
    stems = [Path(n).stem for n in names]
    names_of: dict[str, set[str]] = {}
    for n, st in zip(names, stems):
        names_of.setdefault(st.lower(), set()).add(Path(n).name.lower())
    stems = [Path(n).name.replace(".", "_") if len(names_of[st.lower()]) > 1 else st for n, st in zip(names, stems)]
    seen: dict[str, int] = {}
    out = []
    for st in stems:
        k = seen.get(st.lower(), 0) + 1
        seen[st.lower()] = k
        out.append(st if k == 1 else f"{st}_{k}")
    return out


def depth_at_photo_size(scene: Scene, k: int) -> np.ndarray:
    """View ``k``'s depth resampled (nearest) onto its original photo's pixel grid: ``(H, W)`` of
    the photo, 0 outside the crop the model saw. Depth is z along the optical axis, which a 2D
    resize or crop of the image does not change."""
    ph, pw = (int(x) for x in scene.photo_hw[k])
    h, w = scene.hw
    inv = np.linalg.inv(scene.photo_from_network[k])
    u = np.floor((np.arange(pw) + 0.5) * inv[0, 0] + inv[0, 2]).astype(np.int64)
    v = np.floor((np.arange(ph) + 0.5) * inv[1, 1] + inv[1, 2]).astype(np.int64)
    inside = (v[:, None] >= 0) & (v[:, None] < h) & (u[None] >= 0) & (u[None] < w)
    out = scene.depth[k][v.clip(0, h - 1)[:, None], u.clip(0, w - 1)[None]]
    return np.where(inside, out, 0.0).astype(np.float32)


def _finite_depth(depth: np.ndarray) -> np.ndarray:
    """Depth a PNG can hold: NaN/inf and negative depth (behind the camera) become 0."""
    return np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0).clip(min=0)


def write_depth_maps(scene: Scene, folder, photo_size: bool = False) -> Path:
    """Per view: 16-bit depth PNG (``depth = png * scale``), 8-bit confidence PNG, colour
    previews; ``depth.json`` holds each view's scale. ``photo_size``: the depth PNG on the
    original photo's pixel grid (:func:`depth_at_photo_size`) instead of the network's."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    scales = {}
    for k, stem in enumerate(unique_stems(scene.names)):
        d = _finite_depth(scene.depth[k])
        png = _finite_depth(depth_at_photo_size(scene, k)) if photo_size else d
        scale = float(png.max()) / 65535 if png.max() > 0 else 1.0
        scales[f"{stem}_depth.png"] = scale
        _save_png(PIL.Image.fromarray(np.round(png / scale).astype(np.uint16)), folder / f"{stem}_depth.png")
        valid = scene.mask[k] & (d > 0)
        lo, hi = np.percentile(d[valid], [2, 98]) if valid.any() else (0.0, 1.0)
        prev = colormap((d - lo) / max(hi - lo, 1e-12))
        prev[~valid] = 0
        _save_png(PIL.Image.fromarray(prev), folder / f"{stem}_depth_preview.png")
        conf = scene.conf[k]
        c8 = np.round(255 * (conf - conf.min()) / max(float(conf.max() - conf.min()), 1e-12)).astype(np.uint8)
        _save_png(PIL.Image.fromarray(c8), folder / f"{stem}_conf.png")
        _save_png(PIL.Image.fromarray(colormap(c8 / 255.0)), folder / f"{stem}_conf_preview.png")
    meta = {
        "depth_png": "depth = value * scale (z along the optical axis, scene units)",
        "grid": "original photo pixels (0 outside the crop)" if photo_size else "network pixels (see cameras.json)",
        "scale": scales,
    }
    atomic_write(folder / "depth.json", lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=2)))
    return folder


def write_cameras_json(scene: Scene, path) -> Path:
    """Per view: ``name``, ``cam2world``, and ``K``, ``width``, ``height`` of the original photo,
    ``crop`` (``[x0, y0, x1, y1]`` in photo pixels: what the model saw, before resizing), and the
    ``network`` camera (``K``, ``width``, ``height`` of the image the model saw)."""
    h, w = scene.hw
    views = []
    for k, n in enumerate(scene.names):
        ph, pw = (int(x) for x in scene.photo_hw[k])
        views.append(
            {
                "name": n,
                "cam2world": scene.cam2world[k].tolist(),
                "K": scene.photo_K(k).tolist(),
                "width": pw,
                "height": ph,
                "crop": scene.photo_crop(k),
                "network": {"K": scene.K[k].tolist(), "width": w, "height": h},
            }
        )
    doc = {
        "conventions": "cam2world 4x4, OpenCV axes (x right, y down, z forward); K, width, height and crop in "
        "pixels of the original photo (network: of the image the model saw), pixel centres at +0.5",
        "views": views,
    }
    return atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(doc, indent=2)))


def export_all(scene: Scene, out_dir, depth_photo_size: bool = False) -> dict[str, Path]:
    """Every export into ``out_dir``; returns what went where. ``depth_photo_size``: depth PNGs
    on the photos' pixel grids (see :func:`write_depth_maps`)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return {
        "points": write_ply(scene, out / "points.ply"),
        "glb": write_glb(scene, out / "scene.glb"),
        "viewer": write_viewer(scene, out / "viewer.html"),
        "cameras": write_cameras_json(scene, out / "cameras.json"),
        "colmap": write_colmap(scene, out / "colmap"),
        "depth": write_depth_maps(scene, out / "depth", photo_size=depth_photo_size),
        "scene": scene.save(out / "scene.npz"),
    }
