"""Procedural scenes with exact ground truth: indoor rooms, object-centric turntables, outdoor
streets. Geometry from trimesh primitives; rendering by Embree ray casting (trimesh +
embreex): first-hit triangle from Embree, then the exact hit point from that triangle's plane
in float64, so depth, intrinsics and poses agree to floating-point precision.

Conventions (as everywhere in mono3r): cameras OpenCV (x right, y down, z forward),
``cam2world`` 4x4, ``K`` in pixels with pixel centres at ``+0.5``, depth = z in metres, world
z up. ``valid`` is False where a ray hits nothing (the sky).

Difficulty is set per scene and per surface: texture (``rich``, ``weak``, ``none``),
repetition (``repetitive``: one high-contrast periodic pattern everywhere on that surface),
thin structures (poles, pipes, railings), lighting (``bright``, ``dim``, ``strong``) and
optional specular highlights. ``labels`` gives each pixel's surface class (``SURFACE_CLASSES``),
so metrics can be split by region.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

SURFACE_CLASSES = {
    0: "sky/invalid",
    1: "rich texture",
    2: "weak texture",
    3: "textureless",
    4: "repetitive",
    5: "thin structure",
}
TEXTURES = ("rich", "weak", "none", "repetitive")
_CLASS_OF_TEXTURE = {"rich": 1, "weak": 2, "none": 3, "repetitive": 4}
LIGHTING = {"bright": (0.55, 0.6), "dim": (0.18, 0.22), "strong": (0.08, 1.1)}  # (ambient, directional)


@dataclass
class SyntheticView:
    """One rendered view; readable as a dict too (``view['depth']``)."""

    image: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32, metres, 0 where invalid
    valid: np.ndarray  # (H, W) bool
    K: np.ndarray  # (3, 3) float64, pixels
    cam2world: np.ndarray  # (4, 4) float64
    labels: np.ndarray  # (H, W) uint8, SURFACE_CLASSES
    meta: dict = field(default_factory=dict)

    def __getitem__(self, key):
        return getattr(self, key)


@dataclass
class Material:
    texture: str
    color: np.ndarray
    scale: float
    thin: bool = False
    seed: int = 0


@dataclass
class Difficulty:
    """Mix of surface textures (probabilities over TEXTURES), thin structures, lighting, specular."""

    texture_mix: dict = field(default_factory=lambda: {"rich": 0.5, "weak": 0.2, "none": 0.15, "repetitive": 0.15})
    thin_structures: int = 2
    lighting: str = "bright"
    specular: bool = False

    def to_dict(self) -> dict:
        return {
            "texture_mix": self.texture_mix,
            "thin_structures": self.thin_structures,
            "lighting": self.lighting,
            "specular": self.specular,
        }


# Texture mixes a training set cycles through, so that every surface class is common somewhere.
TEXTURE_MIXES = {
    "balanced": {"rich": 0.5, "weak": 0.2, "none": 0.15, "repetitive": 0.15},
    "textureless": {"rich": 0.2, "weak": 0.2, "none": 0.6},
    "repetitive": {"rich": 0.2, "weak": 0.1, "none": 0.1, "repetitive": 0.6},
    "rich": {"rich": 0.8, "weak": 0.1, "none": 0.05, "repetitive": 0.05},
}


def random_difficulty(seed: int) -> Difficulty:
    """A difficulty drawn from ``seed`` alone (texture mix, thin structures, lighting, specular).

    Separate from the scene's own random stream, so a scene's geometry for a seed does not
    depend on whether its difficulty was drawn."""
    rng = np.random.default_rng((seed, 0xD1FF))
    mix = list(TEXTURE_MIXES)[int(rng.choice(4, p=[0.4, 0.2, 0.2, 0.2]))]
    return Difficulty(
        texture_mix=dict(TEXTURE_MIXES[mix]),
        thin_structures=int(rng.integers(0, 5)),
        lighting=str(rng.choice(list(LIGHTING), p=[0.6, 0.2, 0.2])),
        specular=bool(rng.random() < 0.2),
    )


class SceneGeometry:
    """Triangle soup + per-triangle material index; ``cast`` renders any camera."""

    def __init__(self):
        self.parts: list[trimesh.Trimesh] = []
        self.materials: list[Material] = []

    def add(self, mesh: trimesh.Trimesh, material: Material):
        self.parts.append(mesh)
        self.materials.append(material)

    def build(self):
        mesh = trimesh.util.concatenate(self.parts)
        self.tri_material = np.concatenate([np.full(len(p.faces), k) for k, p in enumerate(self.parts)])
        self.v0 = mesh.triangles[:, 0].astype(np.float64)
        self.normals = mesh.face_normals.astype(np.float64)
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        self.intersector = RayMeshIntersector(mesh)
        self.mesh = mesh
        return self

    def cast(self, origin: np.ndarray, dirs: np.ndarray):
        """First hits of rays ``origin + t * dirs``: ``(t, point, triangle)``; ``t = inf`` on a miss."""
        tri = self.intersector.intersects_first(np.broadcast_to(origin, dirs.shape), dirs)
        t = np.full(len(dirs), np.inf)
        hit = tri >= 0
        n = self.normals[tri[hit]]
        t[hit] = np.einsum("ij,ij->i", n, self.v0[tri[hit]] - origin) / np.einsum("ij,ij->i", n, dirs[hit])
        return t, origin + t[:, None] * dirs, tri


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera-to-world looking from ``eye`` at ``target`` (world z up)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-8:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, y, z, eye
    return c2w


def intrinsics(h: int, w: int, fov_x_deg: float) -> np.ndarray:
    f = 0.5 * w / np.tan(np.radians(fov_x_deg) / 2)
    return np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])


# ------------------------------------------------------------------------------ texturing
def _hash(ix, iy, seed):
    h = (ix * 73856093) ^ (iy * 19349663) ^ (seed * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF) / 65535.0


def _tangent_coords(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """2D surface coordinates: drop the dominant normal axis (box/plane faces are axis aligned)."""
    axis = np.abs(normals).argmax(1)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[axis]
    return np.take_along_axis(points, keep, axis=1)


def shade_texture(mat: Material, uv: np.ndarray) -> np.ndarray:
    """Albedo ``(N, 3)`` in [0, 1] for surface coordinates ``uv (N, 2)`` in metres."""
    base = mat.color[None]
    if mat.texture == "none":
        return np.repeat(base, len(uv), 0)
    if mat.texture == "weak":
        s = 0.03 * np.sin(uv[:, 0] * 1.3 / mat.scale + mat.seed) * np.cos(uv[:, 1] * 0.9 / mat.scale)
        return base * (1 + s[:, None])
    if mat.texture == "repetitive":
        p = (np.floor(uv[:, 0] / mat.scale) + np.floor(uv[:, 1] / mat.scale)) % 2
        stripes = 0.5 + 0.5 * np.sign(np.sin(2 * np.pi * uv[:, 0] / (mat.scale / 2)))
        v = 0.25 + 0.6 * (0.6 * p + 0.4 * stripes)
        return base * 0.3 + 0.7 * v[:, None]
    # rich: hashed cells at two scales plus smooth variation, coloured
    out = np.zeros((len(uv), 3))
    for k, sc in enumerate((mat.scale, mat.scale / 4)):
        ix = np.floor(uv[:, 0] / sc).astype(np.int64)
        iy = np.floor(uv[:, 1] / sc).astype(np.int64)
        for c in range(3):
            out[:, c] += (0.6 if k == 0 else 0.4) * _hash(ix, iy, mat.seed * 3 + c + 17 * k)
    smooth = 0.15 * np.sin(uv[:, 0] * 7.0 / mat.scale + mat.seed) * np.sin(uv[:, 1] * 5.0 / mat.scale)
    return np.clip(0.5 * base + 0.6 * out + smooth[:, None], 0, 1)


# ------------------------------------------------------------------------------ scenes
def _material(rng, difficulty: Difficulty, scale: float, thin=False) -> Material:
    kinds = list(difficulty.texture_mix)
    p = np.array([difficulty.texture_mix[k] for k in kinds], dtype=np.float64)
    tex = kinds[rng.choice(len(kinds), p=p / p.sum())]
    return Material(tex, rng.uniform(0.25, 0.9, 3), scale * rng.uniform(0.6, 1.6), thin, int(rng.integers(1 << 20)))


def _box(extents, centre):
    b = trimesh.creation.box(extents)
    b.apply_translation(centre)
    return b


def _cylinder(radius, a, b, sections=16):
    return trimesh.creation.cylinder(radius=radius, segment=np.array([a, b]), sections=sections)


def _thin(geo, rng, diff, lo, hi, z_max):
    """Poles, horizontal pipes and a railing inside the box ``lo..hi`` (xy) up to ``z_max``."""
    for k in range(diff.thin_structures):
        kind = k % 3
        m = _material(rng, diff, 0.1, thin=True)
        if kind == 0:
            x, y = rng.uniform(lo, hi, 2)
            geo.add(_cylinder(rng.uniform(0.015, 0.04), [x, y, 0], [x, y, z_max]), m)
        elif kind == 1:
            y, z = rng.uniform(lo[1], hi[1]), rng.uniform(0.4 * z_max, 0.9 * z_max)
            geo.add(_cylinder(rng.uniform(0.02, 0.05), [lo[0], y, z], [hi[0], y, z]), m)
        else:
            y = rng.uniform(lo[1], hi[1])
            x0, x1 = sorted(rng.uniform(lo[0], hi[0], 2))
            geo.add(_cylinder(0.02, [x0, y, 0.9], [x1, y, 0.9]), m)
            for x in np.linspace(x0, x1, 5):
                geo.add(_cylinder(0.012, [x, y, 0], [x, y, 0.9]), m)


def build_indoor(rng, diff: Difficulty):
    w, d, h = rng.uniform(5, 8), rng.uniform(5, 8), rng.uniform(2.6, 3.2)
    geo = SceneGeometry()
    room = [
        ("floor", [w, d, 0.02], [0, 0, -0.01]),
        ("ceiling", [w, d, 0.02], [0, 0, h + 0.01]),
        ("wall", [0.02, d, h], [-w / 2, 0, h / 2]),
        ("wall", [0.02, d, h], [w / 2, 0, h / 2]),
        ("wall", [w, 0.02, h], [0, -d / 2, h / 2]),
        ("wall", [w, 0.02, h], [0, d / 2, h / 2]),
    ]
    for _, ext, c in room:
        geo.add(_box(ext, c), _material(rng, diff, 0.5))
    for _ in range(rng.integers(2, 6)):
        ext = rng.uniform([0.4, 0.4, 0.4], [1.6, 1.2, 1.4])
        c = [rng.uniform(-w / 2 + 1, w / 2 - 1), rng.uniform(-d / 2 + 1, d / 2 - 1), ext[2] / 2]
        geo.add(_box(ext, c), _material(rng, diff, 0.25))
    _thin(geo, rng, diff, np.array([-w / 2 + 0.5, -d / 2 + 0.5]), np.array([w / 2 - 0.5, d / 2 - 0.5]), h)
    bounds = dict(
        lo=np.array([-w / 2 + 0.8, -d / 2 + 0.8, 1.2]),
        hi=np.array([w / 2 - 0.8, d / 2 - 0.8, 1.7]),
        target=np.array([0, 0, 1.0]),
        scale=min(w, d),
    )
    return geo.build(), bounds


def build_object(rng, diff: Difficulty):
    geo = SceneGeometry()
    geo.add(_box([12, 12, 0.02], [0, 0, -0.01]), _material(rng, diff, 0.5))
    for sx, sy in ((-6, 0), (6, 0), (0, -6), (0, 6)):
        geo.add(_box([0.02 if sx else 12, 0.02 if sy else 12, 5], [sx, sy, 2.5]), _material(rng, diff, 0.8))
    geo.add(_box([1.4, 1.0, 0.06], [0, 0, 0.72]), _material(rng, diff, 0.15))
    for x, y in ((-0.6, -0.4), (0.6, -0.4), (-0.6, 0.4), (0.6, 0.4)):
        geo.add(_cylinder(0.03, [x, y, 0], [x, y, 0.69]), _material(rng, diff, 0.1, thin=True))
    for _ in range(rng.integers(3, 7)):
        kind = rng.integers(3)
        x, y = rng.uniform([-0.5, -0.35], [0.5, 0.35])
        s = rng.uniform(0.06, 0.16)
        if kind == 0:
            m = trimesh.creation.icosphere(subdivisions=3, radius=s)
            m.apply_translation([x, y, 0.75 + s])
        elif kind == 1:
            m = _box(rng.uniform(s, 2 * s, 3), [x, y, 0.75 + s])
        else:
            m = _cylinder(s * 0.6, [x, y, 0.75], [x, y, 0.75 + 2.5 * s], sections=24)
        geo.add(m, _material(rng, diff, 0.05))
    bounds = dict(target=np.array([0, 0, 0.85]), radius=(1.4, 2.2), elevation=(20, 45), scale=1.5)
    return geo.build(), bounds


def build_outdoor(rng, diff: Difficulty):
    geo = SceneGeometry()
    geo.add(_box([400, 400, 0.02], [0, 0, -0.01]), _material(rng, diff, 2.0))
    for side in (-1, 1):
        x = 0.0
        while x < 120:
            wdt, dep, hgt = rng.uniform(6, 16), rng.uniform(6, 12), rng.uniform(6, 30)
            geo.add(
                _box([wdt, dep, hgt], [x - 20 + wdt / 2, side * (rng.uniform(8, 12) + dep / 2), hgt / 2]),
                _material(rng, diff, 1.5),
            )
            x += wdt + rng.uniform(0.5, 4)
    for k in range(diff.thin_structures + 2):
        x = -10 + 12 * k
        geo.add(_cylinder(0.08, [x, -6.5, 0], [x, -6.5, 6]), _material(rng, diff, 0.2, thin=True))
    bounds = dict(start=np.array([-15.0, 0.0, 1.6]), direction=np.array([1.0, 0, 0]), scale=20.0)
    return geo.build(), bounds


BUILDERS = {"indoor": build_indoor, "object": build_object, "outdoor": build_outdoor}


# ------------------------------------------------------------------------------ cameras
def trajectory(kind: str, scene: str, bounds: dict, n: int, rng, baseline: float | None = None) -> list[np.ndarray]:
    """Camera poses: ``orbit`` (around the target), ``video`` (smooth path), ``pairs`` (random
    pairs sharing a look-at point, baseline ``baseline`` x scene scale, default 0.1), ``pan`` (the
    first view where the kind's usual path starts, the others it turned in place by
    :func:`~mono3r.data.turned.random_turns`: pairs with pure rotation, no parallax; with a
    ``baseline`` b > 0 each turned view's centre also moves by b x scene scale in a random
    direction, mostly horizontal: a rotation with a little parallax)."""
    if kind == "orbit":
        target = bounds.get("target", np.zeros(3))
        r0, r1 = bounds.get("radius", (0.3 * bounds["scale"], 0.4 * bounds["scale"]))
        e0, e1 = bounds.get("elevation", (10, 30))
        start = rng.uniform(0, 2 * np.pi)
        out = []
        for k in range(n):
            a = start + 2 * np.pi * k / max(n, 1) * 0.6
            r, el = rng.uniform(r0, r1), np.radians(rng.uniform(e0, e1))
            eye = target + r * np.array([np.cos(a) * np.cos(el), np.sin(a) * np.cos(el), np.sin(el)])
            if scene == "indoor":
                eye[2] = np.clip(eye[2], 1.0, 2.2)
            out.append(look_at(eye, target + rng.normal(0, 0.03, 3)))
        return out
    if kind == "video":
        if scene == "outdoor":
            start, direction = bounds["start"], bounds["direction"]
            out = []
            for k in range(n):
                eye = start + direction * 1.5 * k + np.array([0, 0.6 * np.sin(0.4 * k), 0])
                out.append(look_at(eye, eye + direction * 10 + np.array([0, 2 * np.sin(0.2 * k), -0.5])))
            return out
        if scene == "object":
            return trajectory("orbit", scene, bounds, n, rng)
        lo, hi = bounds["lo"], bounds["hi"]
        p0, p1 = rng.uniform(lo, hi), rng.uniform(lo, hi)
        target = bounds["target"]
        out = []
        for k in range(n):
            s = k / max(n - 1, 1)
            eye = p0 * (1 - s) + p1 * s
            out.append(look_at(eye, target + np.array([np.sin(3 * s), np.cos(2 * s), 0]) * 0.8))
        return out
    if kind == "pairs":
        b = (baseline or 0.1) * bounds["scale"]
        out = []
        for _ in range((n + 1) // 2):
            first = trajectory("video" if scene != "object" else "orbit", scene, bounds, 1, rng)[0]
            target = first[:3, 3] + first[:3, 2] * rng.uniform(1.5, 3.0) * (bounds["scale"] / 6)
            offset = rng.normal(0, 1, 3)
            offset[2] *= 0.2
            second = look_at(first[:3, 3] + b * offset / np.linalg.norm(offset), target)
            out += [look_at(first[:3, 3], target), second]
        return out[:n]
    if kind == "pan":
        from .turned import random_turns

        first = trajectory(DEFAULT_TRAJECTORY[scene], scene, bounds, 1, rng)[0]
        out = [first]
        for turn in random_turns(rng, n - 1):
            pose = first.copy()
            pose[:3, :3] = first[:3, :3] @ turn
            if baseline:  # drawn only then, so the pure pans of earlier datasets stay as rendered
                offset = rng.normal(0, 1, 3)
                offset[2] *= 0.2
                pose[:3, 3] += baseline * bounds["scale"] * offset / np.linalg.norm(offset)
            out.append(pose)
        return out
    raise ValueError(f"unknown trajectory {kind!r}: expected {', '.join(TRAJECTORIES)}")


TRAJECTORIES = ("orbit", "video", "pairs", "pan")
DEFAULT_TRAJECTORY = {"indoor": "video", "object": "orbit", "outdoor": "video"}
DEFAULT_FOV = {"indoor": 70.0, "object": 50.0, "outdoor": 65.0}


# ------------------------------------------------------------------------------ rendering
def render_view(
    geo: SceneGeometry, c2w: np.ndarray, K: np.ndarray, h: int, w: int, diff: Difficulty, light_dir: np.ndarray
) -> SyntheticView:
    u = np.arange(w) + 0.5
    v = np.arange(h) + 0.5
    uu, vv = np.meshgrid(u, v)
    dirs_cam = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1).reshape(-1, 3)
    dirs = dirs_cam @ c2w[:3, :3].T
    origin = c2w[:3, 3]
    t, pts, tri = geo.cast(origin, dirs)
    hit = np.isfinite(t) & (t > 0)
    depth = np.where(hit, t, 0.0)  # the camera-frame ray has z = 1, so t is the z-depth
    img = np.zeros((h * w, 3))
    img[~hit] = [0.62, 0.74, 0.92]  # sky
    labels = np.zeros(h * w, np.uint8)
    ambient, direct = LIGHTING[diff.lighting]
    idx = np.nonzero(hit)[0]
    mats = geo.tri_material[tri[idx]]
    n = geo.normals[tri[idx]]
    n = n * -np.sign(np.einsum("ij,ij->i", n, dirs[idx]))[:, None]
    lam = np.clip(n @ light_dir, 0, None)
    shade = ambient + direct * lam
    for m in np.unique(mats):
        sel = mats == m
        mat = geo.materials[m]
        uv = _tangent_coords(pts[idx[sel]], n[sel])
        img[idx[sel]] = shade_texture(mat, uv) * shade[sel, None]
        labels[idx[sel]] = 5 if mat.thin else _CLASS_OF_TEXTURE[mat.texture]
    if diff.specular:
        view = -dirs[idx] / np.linalg.norm(dirs[idx], axis=1, keepdims=True)
        half = light_dir[None] + view
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        img[idx] += 0.5 * np.clip(np.einsum("ij,ij->i", n, half), 0, 1)[:, None] ** 40
    image = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(h, w, 3)
    return SyntheticView(
        image=image,
        depth=depth.reshape(h, w).astype(np.float32),
        valid=hit.reshape(h, w),
        K=K.copy(),
        cam2world=c2w.copy(),
        labels=labels.reshape(h, w),
    )


def make_scene(kind: str, seed: int, difficulty: Difficulty | None = None):
    """Geometry, bounds and difficulty of a scene (deterministic from ``seed``)."""
    if kind not in BUILDERS:
        raise ValueError(f"unknown scene kind {kind!r}: expected one of {sorted(BUILDERS)}")
    rng = np.random.default_rng(seed)
    diff = difficulty or Difficulty()
    geo, bounds = BUILDERS[kind](rng, diff)
    return geo, bounds, diff, rng


LIGHT_DIR = (0.4, 0.3, 0.85)  # towards the light, world frame: above, to one side


def render_scene(
    kind: str = "indoor",
    n_views: int = 4,
    size: tuple[int, int] = (224, 224),
    seed: int = 0,
    difficulty: Difficulty | None = None,
    trajectory_kind: str | None = None,
    baseline: float | None = None,
    fov_x: float | None = None,
    light_dir: tuple[float, float, float] | None = None,
) -> list[SyntheticView]:
    """Render ``n_views`` views of a procedural ``kind`` scene ("indoor", "object", "outdoor").
    ``light_dir``: the direction towards the light in the world frame (z up; normalised here);
    None: :data:`LIGHT_DIR`, the one every training and evaluation scene is lit from."""
    h, w = size
    geo, bounds, diff, rng = make_scene(kind, seed, difficulty)
    traj = trajectory_kind or DEFAULT_TRAJECTORY[kind]
    poses = trajectory(traj, kind, bounds, n_views, rng, baseline)
    K = intrinsics(h, w, fov_x or DEFAULT_FOV[kind])
    light = np.asarray(LIGHT_DIR if light_dir is None else light_dir, dtype=np.float64)
    if light.shape != (3,) or not np.linalg.norm(light) > 0:
        raise ValueError(f"light_dir={light_dir!r}: expected a non-zero 3-vector (world frame, z up)")
    light = light / np.linalg.norm(light)
    meta = {
        "kind": kind,
        "seed": seed,
        "trajectory": traj,
        "difficulty": diff.to_dict(),
        "materials": [m.texture + (" (thin)" if m.thin else "") for m in geo.materials],
        "surface_classes": SURFACE_CLASSES,
    }
    views = []
    for c2w in poses:
        v = render_view(geo, c2w, K, h, w, diff, light)
        v.meta = meta
        views.append(v)
    return views
