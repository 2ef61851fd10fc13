"""``viewer.html``: one self-contained page to look at a reconstruction in a browser.

World up: the scene is turned so that the cameras' mean "up" (OpenCV -y) is the page's up,
whatever frame the reconstruction came in (the first camera's, for DUSt3R-style alignment).
Cameras are thin wireframe frustums sized from the scene. Controls: point size, confidence
threshold, one checkbox per view, and "look through" a camera by its button, by clicking its
frustum, or with ``viewer.html#view=K``.

The page embeds the points (float32 positions, uint8 colours, per view sorted by confidence so
a threshold is a draw range) as base64, and three.js (with its TrackballControls) from the copy
that trimesh ships, so it opens offline.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np

from ..checkpoints.state_dict import atomic_write
from .scene import Scene


def _three_js() -> str:
    """three.js + TrackballControls, as bundled in trimesh's viewer template (MIT licensed)."""
    from trimesh import resources, util

    template = util.decompress(resources.get_bytes("templates/viewer.zip"), file_type="zip")["viewer.html.template"]
    text = template.read().decode("utf-8")
    start = text.index("<script>") + len("<script>")
    end = text.index("var camera,controls,scene,renderer,tracklight;")
    return text[start:end]


def world_up_rotation(cam2world: np.ndarray) -> np.ndarray:
    """``(3, 3)`` rotation taking the cameras' mean up (-y of OpenCV cameras) to +y and their
    mean viewing direction, made orthogonal to it, to -z (three.js's convention: y up, a
    default camera looks down -z). ``cam2world (V, 4, 4)``."""
    up = -cam2world[:, :3, 1].mean(0)
    up /= max(np.linalg.norm(up), 1e-12)
    fwd = cam2world[:, :3, 2].mean(0)
    fwd = fwd - fwd.dot(up) * up
    if np.linalg.norm(fwd) < 1e-6:  # cameras looking straight up or down on average
        fwd = np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 0, 1.0])
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    # rows: where right, up and -forward go (x, y, z of the page)
    return np.stack([right, up, -fwd])


def viewer_data(scene: Scene, max_points: int = 200_000, seed: int = 0) -> dict:
    """What the page draws, in page coordinates (see :func:`world_up_rotation`), as JSON-able
    lists and base64 buffers."""
    R = world_up_rotation(scene.cam2world)
    finite = np.isfinite(scene.pts3d).all(-1) & np.isfinite(scene.conf)
    v, r, c = np.nonzero(finite)
    if len(v) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(v), max_points, replace=False))
        v, r, c = v[keep], r[keep], c[keep]
    conf = scene.conf[v, r, c].astype(np.float32)
    order = np.lexsort((-conf, v))  # by view, then confidence high to low
    v, r, c, conf = v[order], r[order], c[order], conf[order]
    xyz = (scene.pts3d[v, r, c].astype(np.float64) @ R.T).astype(np.float32)
    rgb = scene.images[v, r, c].astype(np.uint8)
    centres = scene.cam2world[:, :3, 3] @ R.T
    if len(xyz):
        lo, hi = np.percentile(xyz, [5, 95], axis=0)
        extent = float(np.linalg.norm(hi - lo))
    else:
        extent = float(np.linalg.norm(np.ptp(centres, axis=0))) or 1.0
    h, w = scene.hw
    views = []
    for k, name in enumerate(scene.names):
        rot = R @ scene.cam2world[k, :3, :3]
        sel = np.nonzero(v == k)[0]
        views.append(
            {
                "name": name,
                "centre": centres[k].tolist(),
                "rotation": rot.tolist(),  # columns: the camera's x, y, z axes in page coordinates
                "K": scene.K[k].tolist(),
                "width": w,
                "height": h,
                "start": int(sel[0]) if len(sel) else 0,
                "count": int(len(sel)),
            }
        )
    min_conf = scene.info.get("min_conf")
    return {
        "positions": base64.b64encode(xyz.tobytes()).decode(),
        "colors": base64.b64encode(rgb.tobytes()).decode(),
        "confidence": base64.b64encode(conf.tobytes()).decode(),
        "views": views,
        "frustum_size": 0.06 * max(extent, 1e-6),
        "point_size": 0.002 * max(extent, 1e-6),
        "min_conf": float(min_conf) if min_conf is not None else float(conf.min() if len(conf) else 1.0),
        "max_conf": float(conf.max()) if len(conf) else 1.0,
    }


_PAGE = """<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>mono3r: __TITLE__</title>
<style>
 body { margin: 0; overflow: hidden; font: 13px sans-serif; background: #1e1f22; }
 #panel { position: absolute; top: 8px; left: 8px; background: rgba(255,255,255,0.9); padding: 8px 10px;
          border-radius: 6px; max-height: 90vh; overflow-y: auto; }
 #panel label { display: block; margin: 2px 0; }
 #panel button { margin-left: 6px; font-size: 11px; }
</style></head>
<body>
<div id="panel">
 <b>mono3r</b> <span id="summary"></span>
 <label>point size <input id="size" type="range" min="0.2" max="5" step="0.1" value="1"></label>
 <label>confidence &ge; <span id="confval"></span>
   <input id="conf" type="range" min="0" max="1" step="0.001" value="0"></label>
 <button id="overview">overview</button>
 <div id="views"></div>
</div>
<script>__THREE__</script>
<script>
const DATA = __DATA__;
function decode(b64, Type) {
  const bin = atob(b64), bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  return new Type(bytes.buffer);
}
const positions = decode(DATA.positions, Float32Array);
const colors = decode(DATA.colors, Uint8Array);
const confidence = decode(DATA.confidence, Float32Array);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x1e1f22);
const renderer = new THREE.WebGLRenderer({antialias: true, preserveDrawingBuffer: true});
renderer.setPixelRatio(window.devicePixelRatio);
renderer.setSize(window.innerWidth, window.innerHeight);
document.body.appendChild(renderer.domElement);
const camera = new THREE.PerspectiveCamera(50, window.innerWidth / window.innerHeight, 1e-3, 1e6);
const controls = new THREE.TrackballControls(camera, renderer.domElement);
controls.rotateSpeed = 2.0; controls.staticMoving = true;

const material = new THREE.PointsMaterial({size: DATA.point_size, vertexColors: true, sizeAttenuation: true});
const clouds = [], frustums = [];
const frustumMaterial = new THREE.LineBasicMaterial({color: 0xff8c1a});
DATA.views.forEach((v, k) => {
  const g = new THREE.BufferGeometry();
  g.setAttribute("position", new THREE.BufferAttribute(positions.subarray(3 * v.start, 3 * (v.start + v.count)), 3));
  g.setAttribute("color", new THREE.BufferAttribute(colors.subarray(3 * v.start, 3 * (v.start + v.count)), 3, true));
  const cloud = new THREE.Points(g, material);
  clouds.push(cloud); scene.add(cloud);
  // a wireframe pyramid: apex at the centre, base at depth frustum_size through the image corners
  const K = v.K, s = DATA.frustum_size, R = v.rotation, c = v.centre;
  const corner = (u, w) => {
    const x = (u - K[0][2]) / K[0][0] * s, y = (w - K[1][2]) / K[1][1] * s, z = s;
    return [c[0] + R[0][0] * x + R[0][1] * y + R[0][2] * z, c[1] + R[1][0] * x + R[1][1] * y + R[1][2] * z,
            c[2] + R[2][0] * x + R[2][1] * y + R[2][2] * z];
  };
  const q = [corner(0, 0), corner(v.width, 0), corner(v.width, v.height), corner(0, v.height)];
  const seg = [];
  for (let i = 0; i < 4; i++) { seg.push(c, q[i], q[i], q[(i + 1) % 4]); }
  seg.push(q[0], corner(v.width / 2, -0.15 * v.height), corner(v.width / 2, -0.15 * v.height), q[1]);  // "up" tick
  const fg = new THREE.BufferGeometry();
  fg.setAttribute("position", new THREE.Float32BufferAttribute(seg.flat(), 3));
  const f = new THREE.LineSegments(fg, frustumMaterial);
  f.userData.view = k; frustums.push(f); scene.add(f);
});

const confSlider = document.getElementById("conf"), confVal = document.getElementById("confval");
function confThreshold() { return DATA.min_conf + (DATA.max_conf - DATA.min_conf) * Number(confSlider.value); }
function applyConfidence() {
  const t = confThreshold(); let shown = 0;
  DATA.views.forEach((v, k) => {
    // confidences of a view are sorted high to low: the kept points are a prefix
    let lo = 0, hi = v.count;
    while (lo < hi) { const m = (lo + hi) >> 1; if (confidence[v.start + m] >= t) lo = m + 1; else hi = m; }
    clouds[k].geometry.setDrawRange(0, lo); if (clouds[k].visible) shown += lo;
  });
  confVal.textContent = t.toFixed(2);
  document.getElementById("summary").textContent = `${DATA.views.length} views, ${shown} points`;
  render();
}
confSlider.addEventListener("input", applyConfidence);
document.getElementById("size").addEventListener("input", e => {
  material.size = DATA.point_size * Number(e.target.value); render();
});

function overview() {
  const box = new THREE.Box3();
  clouds.forEach(c => box.expandByObject(c)); frustums.forEach(f => box.expandByObject(f));
  const sphere = box.getBoundingSphere(new THREE.Sphere());
  const d = sphere.radius / Math.tan(camera.fov * Math.PI / 360);
  // from behind and above the cameras, looking along the page's -z with y up
  camera.up.set(0, 1, 0);
  camera.position.copy(sphere.center).add(new THREE.Vector3(0, 0.35 * d, 1.05 * d));
  controls.target.copy(sphere.center); camera.lookAt(sphere.center); camera.updateProjectionMatrix();
  controls.update(); render();
}
function lookThrough(k) {
  const v = DATA.views[k], R = v.rotation, c = v.centre;
  camera.position.set(c[0], c[1], c[2]);
  camera.up.set(-R[0][1], -R[1][1], -R[2][1]);
  const s = DATA.frustum_size * 5;
  controls.target.set(c[0] + R[0][2] * s, c[1] + R[1][2] * s, c[2] + R[2][2] * s);
  camera.fov = 2 * Math.atan(v.height / 2 / v.K[1][1]) * 180 / Math.PI;
  camera.lookAt(controls.target); camera.updateProjectionMatrix(); controls.update(); render();
}
const list = document.getElementById("views");
DATA.views.forEach((v, k) => {
  const row = document.createElement("label");
  const box = document.createElement("input"); box.type = "checkbox"; box.checked = true;
  box.addEventListener("change", () => { clouds[k].visible = frustums[k].visible = box.checked; applyConfidence(); });
  const btn = document.createElement("button"); btn.textContent = "look through";
  btn.addEventListener("click", e => { e.preventDefault(); location.hash = "view=" + k; });
  row.append(box, " " + v.name, btn); list.appendChild(row);
});
document.getElementById("overview").addEventListener("click", () => {
  history.replaceState(null, "", " "); overview();
});

const raycaster = new THREE.Raycaster(), mouse = new THREE.Vector2();
raycaster.params.Line.threshold = DATA.frustum_size * 0.1;
let down = null;
renderer.domElement.addEventListener("pointerdown", e => { down = [e.clientX, e.clientY]; });
renderer.domElement.addEventListener("pointerup", e => {
  if (!down || Math.hypot(e.clientX - down[0], e.clientY - down[1]) > 3) return;  // a drag, not a click
  mouse.set(e.clientX / window.innerWidth * 2 - 1, -e.clientY / window.innerHeight * 2 + 1);
  raycaster.setFromCamera(mouse, camera);
  const hit = raycaster.intersectObjects(frustums.filter(f => f.visible));
  if (hit.length) location.hash = "view=" + hit[0].object.userData.view;
});
function fromHash() {
  const m = /view=(\\d+)/.exec(location.hash);
  if (m && Number(m[1]) < DATA.views.length) lookThrough(Number(m[1])); else overview();
}
window.addEventListener("hashchange", fromHash);
window.addEventListener("resize", () => {
  camera.aspect = window.innerWidth / window.innerHeight; camera.updateProjectionMatrix();
  renderer.setSize(window.innerWidth, window.innerHeight); controls.handleResize(); render();
});
controls.addEventListener("change", render);
function render() { renderer.render(scene, camera); }
function animate() { requestAnimationFrame(animate); controls.update(); }
applyConfidence(); fromHash(); animate();
</script></body></html>
"""


def write_viewer(scene: Scene, path, max_points: int = 200_000) -> Path:
    """Write the viewer page for ``scene`` (see the module docstring), atomically."""
    data = json.dumps(viewer_data(scene, max_points)).replace("</", "<\\/")  # no "</script>" inside
    title = ", ".join(scene.names[:3]) + (" ..." if scene.num_views > 3 else "")
    head, rest = _PAGE.replace("__TITLE__", title.replace("&", "&amp;").replace("<", "&lt;")).split("__THREE__")
    middle, tail = rest.split("__DATA__")
    html = head + _three_js() + middle + data + tail
    return atomic_write(path, lambda tmp: Path(tmp).write_text(html, encoding="utf-8"))
