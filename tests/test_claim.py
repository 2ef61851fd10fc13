"""The pieces of the paper's claim in miniature: region-split depth metrics, failures in the
pose metrics, the held-out benchmark, and eval's named baselines and COLMAP."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from conftest import parity_file, tiny_checkpoint_args

from mono3r.data import write_dataset
from mono3r.data.splits import EVAL
from mono3r.data.synthetic import render_scene
from mono3r.eval.benchmarks import HELDOUT_FIRST_SEED, HELDOUT_SEQUENCES, heldout_sequence, load_synthetic_heldout
from mono3r.eval.metrics import pose_metrics, region_depth_metrics


def test_region_metrics_perfect_and_known_errors():
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 5, (2, 8, 10))
    labels = np.tile(np.arange(1, 6).repeat(2), (2, 8, 1))  # columns: classes 1..5, two each
    valid = np.ones_like(gt, bool)
    perfect = region_depth_metrics(3.0 * gt, gt, valid, labels)  # any scale: median scaling
    assert all(abs(perfect[f"absrel@{k}"]) < 1e-12 and perfect[f"delta@{k}"] == 1 for k in ("rich", "thin", "all"))
    # a 10 % error on the textureless columns only, scored by hand
    pred = gt.copy()
    pred[labels == 3] *= 1.1
    m = region_depth_metrics(pred, gt, valid, labels)
    scale = np.array([np.median(gt[v]) / np.median(pred[v]) for v in range(2)])[:, None, None]
    rel = np.abs(scale * pred - gt) / gt
    ratio = np.maximum(scale * pred / gt, gt / (scale * pred))
    for name, cls in (("rich", 1), ("textureless", 3), ("thin", 5)):
        assert m[f"absrel@{name}"] == pytest.approx(rel[labels == cls].mean(), abs=1e-12)
        assert m[f"delta@{name}"] == pytest.approx((ratio[labels == cls] < 1.25).mean())
    assert m["absrel@all"] == pytest.approx(rel.mean(), abs=1e-12)
    assert m["absrel@textureless"] > 0.05 > m["absrel@rich"]
    assert np.isnan(region_depth_metrics(gt, gt, valid)["absrel@rich"])  # no labels: @all only


def test_unregistered_views_count_as_failures():
    c2w = np.tile(np.eye(4), (4, 1, 1))
    c2w[:, 0, 3] = np.arange(4)
    assert pose_metrics(c2w, c2w)["RRA@5"] == 1
    m = pose_metrics(c2w, c2w, registered=[True, True, True, False])
    assert m["RRA@15"] == m["RTA@15"] == pytest.approx(3 / 6)  # 3 of 6 pairs lack view 3
    assert m["mAA@30"] == pytest.approx(0.5)


def test_heldout_benchmark_is_fixed_and_in_the_eval_split():
    assert HELDOUT_SEQUENCES >= 30
    assert all(HELDOUT_FIRST_SEED + k in EVAL for k in range(HELDOUT_SEQUENCES))
    seqs = load_synthetic_heldout(n_frames=2, size=(32, 32))
    names = [s.name for s in seqs]
    assert len(names) == HELDOUT_SEQUENCES and len(set(names)) == len(names)
    assert sum("textureless" in n for n in names) == 6 and sum("repetitive" in n for n in names) == 6
    assert {n.split("-")[1] for n in names} == {"indoor", "object", "outdoor"}
    frame = seqs[0].frames[0].load()
    again = load_synthetic_heldout(n_frames=2, size=(32, 32), n_sequences=1)[0].frames[0].load()
    assert np.array_equal(frame["image"], again["image"]) and frame["labels"].shape == (32, 32)
    assert (frame["labels"] == 3).mean() > 0.3  # dominated by textureless surfaces
    # the benches render a sequence from the same description the benchmark reads
    name, kind, seed, diff = heldout_sequence(0)
    assert name == names[0] and seed == HELDOUT_FIRST_SEED and kind == "indoor"
    view = render_scene(kind, n_views=2, size=(32, 32), seed=seed, difficulty=diff)[0]
    assert np.array_equal(view.image, frame["image"])
    with pytest.raises(ValueError, match=f"held-out sequence {HELDOUT_SEQUENCES}: expected 0 <= k <"):
        heldout_sequence(HELDOUT_SEQUENCES)


def test_eval_names_baselines_and_runs_colmap(tmp_path):
    from mono3r.cli import main

    base = str(parity_file("dust3r", "models", "tiny_linear.pth"))  # a separately given model
    out = tmp_path / "out"
    args = ["eval", "--benchmark", "synthetic-heldout", *tiny_checkpoint_args(), "--baseline", base]
    args += ["--methods", "colmap", "--limit", "1", "--frames", "3", "--size", "64", "--iters", "2"]
    assert main([*args, "--out", str(out), "--quiet"]) == 0
    rows = {r["method"]: r for r in csv.DictReader(open(out / "summary.csv"))}
    assert set(rows) == {tiny_checkpoint_args()[1], base, "colmap", "Δ"}
    for col in ("RRA@15", "RTA@15", "mAA@30", "acc_mean", "comp_mean", "absrel@all", "absrel@textureless"):
        assert col in rows["colmap"]
    assert 0 <= float(rows["colmap"]["registered"]) <= 1 and float(rows[base]["registered"]) == 1
    assert float(rows[base]["absrel@all"]) >= 0 and rows["colmap"]["absrel@all"] == "nan"
    delta = float(rows["Δ"]["absrel@all"])
    assert abs(delta - (float(rows[tiny_checkpoint_args()[1]]["absrel@all"]) - float(rows[base]["absrel@all"]))) < 1e-5


def test_heldout_ground_truth_nearer_than_the_minimum_depth_is_not_scored():
    from mono3r.eval.benchmarks import HELDOUT_MIN_DEPTH

    seq = load_synthetic_heldout(n_frames=10, size=(48, 48), n_sequences=7)[6]  # a camera grazes a wall
    frames = [f.load() for f in seq.frames]
    near = sum(int(((f["depth"] > 0) & (f["depth"] < HELDOUT_MIN_DEPTH)).sum()) for f in frames)
    assert near > 0  # the rendering has them ...
    for f in frames:  # ... and the benchmark does not count them
        assert not f["valid"][(f["depth"] < HELDOUT_MIN_DEPTH)].any() and f["valid"][f["depth"] >= 0.5].all()


def test_training_scenes_are_the_recipes_training_scenes(tmp_path):
    from mono3r.data.dataset import load_view
    from mono3r.data.splits import TRAIN
    from mono3r.eval.heldout import training_scenes

    root = tmp_path / "train"
    write_dataset(root, scenes=3, views=2, kind="mixed", seed=0, size=(32, 32), vary_difficulty=True, progress=False)
    seen = training_scenes(3, 2, size=(32, 32))
    for s, views in enumerate(seen):
        assert s in TRAIN
        for k, v in enumerate(views):
            stored = load_view(root / f"scene_{s:06d}", k)
            assert np.array_equal(stored["image"], v.image)
            np.testing.assert_allclose(stored["cam2world"], v.cam2world, atol=1e-6)
