"""``torchrun ... reconstruct``: the pairs split over 2 CPU processes give the one-process result."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import PIL.Image
import torch
from conftest import REPO_ROOT, tiny_checkpoint_args

from mono3r.cli import main
from mono3r.io.scene import Scene


def test_two_processes_reconstruct_like_one(tmp_path):
    src = tmp_path / "photos"
    src.mkdir()
    yy, xx = np.mgrid[0:48, 0:64]
    for k in range(4):
        img = np.stack([np.sin(xx / 6 + k) * 120 + 128, np.cos(yy / 5 - k) * 120 + 128, (xx * 3 + yy + k) % 255], -1)
        PIL.Image.fromarray(img.astype(np.uint8)).save(src / f"im{k}.png")
    args = ["reconstruct", str(src), *tiny_checkpoint_args(), "--size", "64", "--iters", "3", "--quiet"]
    # the reference on one thread, as each rank runs (OMP_NUM_THREADS=1): the thread count changes
    # float summation order, which the alignment's iterations carry to ~1e-5 in the cameras
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert main([*args, "--out", str(tmp_path / "one"), "--min-conf", "1"]) == 0
    finally:
        torch.set_num_threads(threads)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO_ROOT)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    cmd += ["-m", "mono3r.cli", *args, "--out", str(tmp_path / "two"), "--min-conf", "1"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-8000:]
    one, two = Scene.load(tmp_path / "one" / "scene.npz"), Scene.load(tmp_path / "two" / "scene.npz")
    assert two.info["pairs"] == one.info["pairs"] == 12
    np.testing.assert_allclose(two.cam2world, one.cam2world, atol=1e-5)
    np.testing.assert_allclose(two.pts3d, one.pts3d, atol=1e-4 * np.abs(one.pts3d).max())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one", "photos", "two"]  # rank 1 wrote nothing
