"""Metrics reproduce the public reference implementations' numbers."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import parity_file

from mono3r.eval.metrics import (
    accuracy_completion,
    icp_point_to_point,
    mean_average_accuracy,
    pointcloud_metrics,
    pose_metrics,
    relative_pose_errors,
    spann3r_normalize,
)

IMPLS = {
    "fast3r": "camera_i",
    "vggt_order": "camera_i",
    "pi3": "camera_j",
    "posediffusion": "camera_j",
    "vggsfm": "camera_j",
}
FLOAT32_ROWS = {"posediffusion", "vggsfm"}


@pytest.mark.parametrize("case", ["noisy10", "identity10"])
def test_pose_metrics_match_every_implementation(case):
    d = np.load(parity_file("metrics", f"pose_{case}.npz"))
    expected = json.loads(parity_file("metrics", "pose_expected.json").read_text())[case]
    for impl, conv in IMPLS.items():
        m = pose_metrics(d["pred_c2w"], d["gt_c2w"], translation=conv, thresholds=(5, 10, 15, 30))
        e = expected[impl]
        for t in (5, 10, 15, 30):
            assert m[f"RRA@{t}"] == e[f"RRA@{t}"] and m[f"RTA@{t}"] == e[f"RTA@{t}"], (impl, t)
        tol = 1e-6 if impl in FLOAT32_ROWS else 1e-9
        assert abs(m["mAA@30"] - e["mAA@30_np_histogram"]) < tol
        if "mAA@30_torch_histc" in e:
            rot, trans = relative_pose_errors(d["pred_c2w"], d["gt_c2w"], conv)
            assert abs(mean_average_accuracy(np.maximum(rot, trans), 30, "histc") - e["mAA@30_torch_histc"]) < tol


def test_per_pair_errors():
    d = np.load(parity_file("metrics", "pose_noisy10.npz"))
    for impl, conv in IMPLS.items():
        rot, trans = relative_pose_errors(d["pred_c2w"], d["gt_c2w"], conv)
        ref_tol = 5e-2 if impl in FLOAT32_ROWS else 1e-6
        assert np.abs(trans - d[f"{impl}_trans_err_deg"]).max() < ref_tol
        if impl in ("vggt_order", "pi3", "vggsfm"):  # quaternion-form rotation rows
            assert np.abs(rot - d[f"{impl}_rot_err_deg"]).max() < ref_tol
    ident = np.load(parity_file("metrics", "pose_identity10.npz"))
    rot, trans = relative_pose_errors(ident["pred_c2w"], ident["gt_c2w"])
    assert rot.max() < 1e-5  # no PyTorch3D-style 0.4 degree floor


def test_pose_metrics_names_and_gauge_invariance():
    d = np.load(parity_file("metrics", "pose_noisy10.npz"))
    m = pose_metrics(d["pred_c2w"], d["gt_c2w"])
    assert set(m) == {"RRA@5", "RRA@10", "RRA@15", "RTA@5", "RTA@10", "RTA@15", "mAA@30"}
    S = np.eye(4)
    S[:3, :3] = 3.0 * np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    S[:3, 3] = [1, 2, 3]
    moved = S @ d["pred_c2w"]
    moved[:, :3, :3] /= 3.0  # a similarity of the world leaves relative angles unchanged
    assert pose_metrics(moved, d["gt_c2w"]) == pytest.approx(m, abs=1e-12)


def test_pointcloud_metrics_match_references():
    d = np.load(parity_file("metrics", "pointcloud_sim3.npz"))
    e = json.loads(parity_file("metrics", "pointcloud_expected.json").read_text())

    def close(m, ref, tol):
        for ours, theirs in (
            ("acc_mean", "acc"),
            ("acc_med", "acc_med"),
            ("comp_mean", "comp"),
            ("comp_med", "comp_med"),
        ):
            assert abs(m[ours] - ref[theirs]) < tol, (ours, m[ours], ref[theirs])

    close(pointcloud_metrics(d["pred_pts"], d["gt_pts"], d["valid"]), e["pi3_after_umeyama"], 1e-9)
    close(
        pointcloud_metrics(d["pred_pts"], d["gt_pts"], d["valid"], conf=d["conf"], align="weighted"),
        e["roma_conf_weighted_sim3_metrics"],
        1e-9,
    )
    close(
        pointcloud_metrics(d["pred_pts"], d["gt_pts"], d["valid"], conf=d["conf"], align="topk", view_id=d["view_id"]),
        e["fast3r_metrics"],
        1e-5,
    )
    m = pointcloud_metrics(d["pred_pts"], d["gt_pts"], d["valid"], icp_max_dist=0.1, normals=True)
    close(m, e["pi3_after_icp"], 1e-4)  # our ICP, not Open3D's: the README's ~1e-4
    for k in ("nc1", "nc2"):
        assert abs(m[k] - e["pi3_after_icp"][k]) < 2e-3


def test_spann3r_normalisation_and_metrics():
    s = np.load(parity_file("metrics", "spann3r_norm.npz"))
    e = json.loads(parity_file("metrics", "spann3r_norm_expected.json").read_text())
    pw, gw, info = spann3r_normalize(s["pred_cam1"], s["gt_world"], s["gt_c2w"], s["valid"])
    assert np.abs(pw - s["pred_world_before_icp"]).max() < 1e-5  # upstream ran in float32
    for k in ("gt_shift_z", "pred_shift_z", "gt_scale", "pred_scale"):
        assert abs(info[k] - e[k]) < 1e-6
    v = s["valid"]
    T = icp_point_to_point(pw[v], gw[v], 0.1)
    m = accuracy_completion(pw[v] @ T[:3, :3].T + T[:3, 3], gw[v])
    for ours, theirs in (("acc_mean", "acc"), ("acc_med", "acc_med"), ("comp_mean", "comp"), ("comp_med", "comp_med")):
        assert abs(m[ours] - e[theirs]) < 3e-4
