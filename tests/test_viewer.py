"""viewer.html's data: world up, points sorted for the confidence slider, one frustum per view.
(The page itself is checked in a real browser by bench/viewer_check.py.)"""

from __future__ import annotations

import base64
import json

import numpy as np

from mono3r.data.synthetic import look_at
from mono3r.io.scene import Scene
from mono3r.io.viewer import viewer_data, world_up_rotation, write_viewer


def _cameras(frame: np.ndarray) -> np.ndarray:
    """Cameras on an arc looking at the origin, z up, expressed in ``frame`` (a world-to-new 4x4)."""
    poses = [look_at([4 * np.cos(a), 4 * np.sin(a), 1.6], [0, 0, 1.6]) for a in np.linspace(0.2, 1.4, 5)]
    return np.stack([frame @ p for p in poses])


def test_world_up_becomes_the_page_up():
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    frame = np.eye(4)
    frame[:3, :3] = q * np.sign(np.linalg.det(q))  # any rotation: e.g. the first camera's frame
    R = world_up_rotation(_cameras(frame))
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
    up_in_frame = frame[:3, :3] @ np.array([0, 0, 1.0])
    assert np.dot(R @ up_in_frame, [0, 1, 0]) > 0.99  # the cameras are level: their up is world up


def test_viewer_data_and_page(tmp_path):
    v, h, w = 3, 12, 16
    rng = np.random.default_rng(1)
    conf = rng.uniform(1, 9, (v, h, w)).astype(np.float32)
    pts = rng.normal(size=(v, h, w, 3)).astype(np.float32)
    pts[0, 0, 0] = np.nan  # left out
    scene = Scene(
        names=["a.png", "b</script>.png", "c.png"],
        images=rng.integers(0, 255, (v, h, w, 3), dtype=np.uint8),
        pts3d=pts,
        depth=np.ones((v, h, w), np.float32),
        conf=conf,
        mask=conf > 3,
        cam2world=_cameras(np.eye(4))[:v],
        K=np.tile(np.array([[20.0, 0, 8], [0, 20, 6], [0, 0, 1]]), (v, 1, 1)),
        info={"min_conf": 3.0},
    )
    d = viewer_data(scene)
    c = np.frombuffer(base64.b64decode(d["confidence"]), np.float32)
    assert [x["count"] for x in d["views"]] == [h * w - 1, h * w, h * w] and len(c) == 3 * h * w - 1
    for x in d["views"]:
        part = c[x["start"] : x["start"] + x["count"]]
        assert (np.diff(part) <= 0).all()  # high to low: a threshold keeps a prefix
    assert d["min_conf"] == 3.0 and d["frustum_size"] > 0
    html = write_viewer(scene, tmp_path / "viewer.html").read_text()
    assert "THREE.TrackballControls" in html and "b<\\/script>.png" in html and "b</script>" not in html
    data = html[html.index("const DATA = ") + 13 : html.index(";\nfunction decode")]
    assert json.loads(data)["views"][1]["name"] == "b</script>.png"
