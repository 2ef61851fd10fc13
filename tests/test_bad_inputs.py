"""A corpus of bad inputs, generated here: each gets a clear error that names the file or the
argument, within 5 s, and leaves no output behind."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import PIL.Image
import pytest
import torch
from conftest import parity_file, tiny_checkpoint_args

from mono3r.checkpoints import CheckpointError, load_monocular, load_pairwise
from mono3r.checkpoints.state_dict import allow_nonfinite_weights
from mono3r.cli import main
from mono3r.io.export import unique_stems
from mono3r.io.images import ImageLoadError, load_images
from mono3r.io.outdir import OutputFolderError, output_folder, recover

FAST_S = 5.0


class _Clock:
    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.s = time.perf_counter() - self.t0
        assert self.s < FAST_S, f"took {self.s:.1f} s, expected under {FAST_S} s"


def _refused(fn, *match: str, exc=CheckpointError) -> str:
    """Call ``fn``; it must raise ``exc`` quickly with every ``match`` in a short message."""
    with _Clock(), pytest.raises(exc) as info:
        fn()
    msg = str(info.value)
    for m in match:
        assert m in msg, f"{m!r} not in {msg!r}"
    assert len(msg) < 600, f"message of {len(msg)} characters"
    return msg


# --- checkpoints ----------------------------------------------------------------------------------


def _official(tmp_path: Path, model_string=None, state_edit=None, name="bad.pth") -> Path:
    with torch.serialization.safe_globals([argparse.Namespace]):
        ckpt = torch.load(parity_file("dust3r", "models", "tiny_linear.pth"), weights_only=True)
    if model_string is not None:
        ckpt["args"].model = model_string
    if state_edit is not None:
        state_edit(ckpt["model"])
    path = tmp_path / name
    torch.save(ckpt, path)
    return path


TINY = (
    "AsymmetricCroCo3DStereo(pos_embed='RoPE100', img_size=(64, 64), head_type='linear', output_mode='pts3d', "
    "depth_mode=('exp', -inf, inf), conf_mode=('exp', 1, inf), enc_embed_dim=48, enc_depth=2, enc_num_heads=2, "
    "dec_embed_dim=64, dec_depth=4, dec_num_heads=4)"
)


@pytest.mark.parametrize(
    "change, key, expected",
    [
        ("enc_depth=2", "enc_depth=10**9", "enc_depth"),  # not a literal
        ("enc_depth=2", "enc_depth=1000000000", "expected an integer in [1, 256]"),
        ("enc_embed_dim=48", "enc_embed_dim=1000000000", "expected an integer in [1, 16384]"),
        ("enc_embed_dim=48", "enc_embed_dim=64.0", "enc_embed_dim"),
        ("enc_num_heads=2", "enc_num_heads=True", "enc_num_heads"),
        ("enc_depth=2", "enc_depth='3'", "enc_depth"),
        ("head_type='linear'", "head_type='mlp'", "head_type"),
    ],
)
def test_model_string_values_are_checked_before_building(tmp_path, change, key, expected):
    path = _official(tmp_path, TINY.replace(change, key))
    msg = _refused(lambda: load_pairwise(path), str(path), expected)
    assert "model string" in msg


def test_model_string_nesting_and_length_are_bounded(tmp_path):
    deep = TINY.replace("img_size=(64, 64)", "img_size=" + "(" * 200 + "64" + ")" * 200)
    _refused(lambda: load_pairwise(_official(tmp_path, deep, name="deep.pth")), "nests brackets 201 deep")
    huge = TINY[:-1] + ", freeze='" + "x" * 5_000_000 + "')"
    msg = _refused(lambda: load_pairwise(_official(tmp_path, huge, name="huge.pth")), "characters, expected at most")
    assert "x" * 61 not in msg  # an excerpt, not the 5 MB string


def _hf(tmp_path: Path, edit) -> Path:
    d = tmp_path / "hf"
    shutil.copytree(parity_file("dust3r", "models", "tiny_linear_hf"), d)
    cfg = json.loads((d / "config.json").read_text())
    cfg = edit(cfg)
    (d / "config.json").write_text(json.dumps(cfg))
    return d


@pytest.mark.parametrize(
    "edit, expected",
    [
        (lambda c: {**c, "dec_depth": 10**7}, "'dec_depth' = 10000000: expected an integer in [1, 256]"),
        (lambda c: {**c, "enc_depth": "3"}, "'enc_depth' = '3'"),
        (lambda c: {**c, "depth_mode": None}, "'depth_mode' = None"),
        (lambda c: {**c, "enc_embed_dim": 64.0}, "'enc_embed_dim' = 64.0"),
        (lambda c: [1, 2, 3], "expected a JSON object"),
        (lambda c: {**c, "img_size": [64, -1]}, "img_size"),
    ],
)
def test_hf_config_values_are_checked(tmp_path, edit, expected):
    d = _hf(tmp_path, edit)
    _refused(lambda: load_pairwise(d), "config.json", expected)


def _moge(tmp_path: Path, edit) -> Path:
    ckpt = torch.load(parity_file("moge", "tiny_v1", "model.pt"), weights_only=True)
    edit(ckpt["model_config"])
    path = tmp_path / "moge.pt"
    torch.save(ckpt, path)
    return path


@pytest.mark.parametrize(
    "key, value, expected",
    [
        ("num_res_blocks", 10**8, "'num_res_blocks' = 100000000"),
        ("intermediate_layers", "four", "'intermediate_layers' = 'four'"),
        ("remap_output", "eval", "'remap_output' = 'eval'"),
        ("trained_area_range", [1], "'trained_area_range' = [1]"),
        ("dim_upsample", [72, 48.5, 64], "'dim_upsample[1]' = 48.5"),
        ("encoder", None, "'encoder' = None"),
    ],
)
def test_moge_config_values_are_checked(tmp_path, key, value, expected):
    path = _moge(tmp_path, lambda c: c.__setitem__(key, value))
    _refused(lambda: load_monocular(path), str(path), "MoGe v1 model_config", expected)


@pytest.mark.parametrize(
    "edit, expected",
    [
        (lambda s: s.__setitem__("mask_token", s["mask_token"].long()), "'mask_token' has dtype torch.int64"),
        (lambda s: s.__setitem__("mask_token", s["mask_token"] > 0), "'mask_token' has dtype torch.bool"),
        (lambda s: s.__setitem__("mask_token", s["mask_token"].to(torch.complex64)), "torch.complex64"),
        (lambda s: s.__setitem__("mask_token", [1.0, 2.0]), "'mask_token' is a list, expected a tensor"),
        (lambda s: s.__setitem__("mask_token", torch.full_like(s["mask_token"], float("nan"))), "NaN/inf"),
    ],
)
def test_weights_are_checked_key_by_key(tmp_path, edit, expected):
    path = _official(tmp_path, state_edit=edit)
    _refused(lambda: load_pairwise(path), str(path), expected)


def test_nonfinite_weights_load_only_when_allowed(tmp_path, two_photos, capsys):
    def poison(s):
        s["mask_token"] = s["mask_token"].clone()  # used in pretraining only: inference stays finite
        s["mask_token"].view(-1)[0] = float("inf")

    path = _official(tmp_path, state_edit=poison)
    _refused(lambda: load_pairwise(path), "'mask_token' holds 1 NaN/inf value(s)", "--allow-nonfinite")
    with allow_nonfinite_weights():
        net = load_pairwise(path)
    assert torch.isinf(net.mask_token).sum() == 1
    args = ["reconstruct", str(two_photos), "--checkpoint", str(path), "--size", "64", "--quiet"]
    assert main([*args, "--out", str(tmp_path / "refused")]) == 2
    assert "--allow-nonfinite" in capsys.readouterr().err and not (tmp_path / "refused").exists()
    assert main(["--allow-nonfinite", *args, "--out", str(tmp_path / "out")]) == 0


# --- images ---------------------------------------------------------------------------------------


def _png_claiming(path: Path, width: int, height: int) -> Path:
    """A tiny PNG whose header claims ``width x height`` (its data would not fill that)."""
    PIL.Image.new("L", (16, 16)).save(path)
    data = bytearray(path.read_bytes())
    ihdr = data[12:29]  # b"IHDR" + 13 bytes
    ihdr[4:12] = struct.pack(">II", width, height)
    data[12:29] = ihdr
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(ihdr)))
    path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize(
    "size, expected",
    [
        ((40_000, 40_000), "decompression bomb"),  # PIL's own bomb limit
        ((12_000, 9_000), "108 MP, more than the 100 MP"),
        ((1, 20_000), "below 16 px"),
        ((100, 20_000), "aspect 200.0:1, beyond the 8:1"),
        ((1, 1), "below 16 px"),
        ((8, 8), "below 16 px"),
    ],
)
def test_images_refused_from_their_header(tmp_path, size, expected):
    path = _png_claiming(tmp_path / "x.png", *size)
    _refused(lambda: load_images([path, path]), "x.png", expected, exc=ImageLoadError)


def test_small_image_warns_and_odd_files_are_named(tmp_path):
    small = tmp_path / "small.png"
    PIL.Image.new("RGB", (64, 48), (10, 20, 30)).save(small)
    with pytest.warns(UserWarning, match="small.png: 64x48 is far below the network size 224"):
        load_images([small], size=224)
    empty = tmp_path / "empty.jpg"
    empty.write_bytes(b"")
    _refused(lambda: load_images([empty]), "empty.jpg", "empty", exc=ImageLoadError)
    text = tmp_path / "notes.png"
    text.write_text("not an image")
    _refused(lambda: load_images([text]), "notes.png", "cannot read as an image", exc=ImageLoadError)


def test_output_stems_are_unique():
    names = ["view.png", "view.jpg", "a.png", "a.png", "B.png", "b.PNG", "c.png"]
    stems = unique_stems(names)
    assert len({s.lower() for s in stems}) == len(names)
    assert stems[0] != stems[1] and stems[-1] == "c"


# --- output folders -------------------------------------------------------------------------------


def test_output_folder_is_all_or_nothing(tmp_path):
    out = tmp_path / "out"
    with output_folder(out) as tmp:
        (tmp / "a.txt").write_text("one")
    assert (out / "a.txt").read_text() == "one"
    # a failure part-way leaves the previous output as it was, and no temporary folder
    with pytest.raises(RuntimeError), output_folder(out, overwrite=True) as tmp:
        (tmp / "b.txt").write_text("half")
        raise RuntimeError("killed")
    assert sorted(p.name for p in out.iterdir()) == ["a.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    # non-empty without overwrite: refused; with it: replaced whole
    _refused(lambda: output_folder(out).__enter__(), "not empty", "--overwrite", exc=OutputFolderError)
    with output_folder(out, overwrite=True) as tmp:
        (tmp / "c.txt").write_text("two")
    assert sorted(p.name for p in out.iterdir()) == ["c.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_locks_and_what_killed_runs_leave(tmp_path):
    out = tmp_path / "out"
    lock = tmp_path / ".out.lock"
    lock.write_text(str(os.getppid()))  # a live process holds it
    msg = _refused(lambda: output_folder(out).__enter__(), "another mono3r run", exc=OutputFolderError)
    assert str(os.getppid()) in msg and not out.exists()
    dead = _dead_pid()
    lock.write_text(str(dead))  # a killed run's lock is taken over
    (tmp_path / f".out.tmp-{dead}").mkdir()  # ... and its half-written folder removed
    with output_folder(out) as tmp:
        (tmp / "new.txt").write_text("x")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    # killed between moving the old output aside and renaming the new one in: the old comes back
    shutil.move(out, tmp_path / f".out.old-{dead}")
    recover(out)
    assert (out / "new.txt").is_file() and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


@pytest.fixture(scope="module")
def two_photos(tmp_path_factory):
    d = tmp_path_factory.mktemp("two")
    yy, xx = np.mgrid[0:64, 0:64]
    for k in range(2):
        img = np.stack([np.sin(xx / 5 + k) * 120 + 128, np.cos(yy / 4 - k) * 120 + 128, (xx * yy) % 255], -1)
        PIL.Image.fromarray(img.astype(np.uint8)).save(d / f"view{k}.png")
    return d


def _reconstruct(photos, out, *extra) -> int:
    args = ["reconstruct", str(photos), *tiny_checkpoint_args(), "--out", str(out), "--size", "64", "--quiet"]
    return main([*args, *extra])


def test_reconstruct_refuses_a_full_out_and_replaces_it_whole(two_photos, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "stale.txt").write_text("from another run")
    with _Clock():
        assert _reconstruct(two_photos, out) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["stale.txt"]
    assert _reconstruct(two_photos, out, "--overwrite", "--min-conf", "1") == 0
    names = sorted(p.name for p in out.iterdir())
    assert "stale.txt" not in names and "cameras.json" in names and "viewer.html" in names
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_equal_stems_get_their_own_depth_maps(two_photos, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    PIL.Image.open(two_photos / "view0.png").save(src / "view.png")
    PIL.Image.open(two_photos / "view1.png").convert("RGB").save(src / "view.jpg", quality=95)
    out = tmp_path / "out"
    assert _reconstruct(src, out, "--min-conf", "1") == 0
    depth = sorted(p.name for p in (out / "depth").glob("*_depth.png"))
    assert depth == ["view_jpg_depth.png", "view_png_depth.png"]


# --- arguments ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "extra, expected",
    [
        (["--iters", "-5"], "--iters: -5 is below the minimum 1"),
        (["--iters", "0"], "--iters: 0 is below the minimum 1"),
        (["--min-conf", "nan"], "--min-conf: 'nan': expected a finite number"),
        (["--batch-size", "0"], "--batch-size: 0 is below the minimum 1"),
        (["--device", "tpu"], "--device: 'tpu': expected cpu, cuda, cuda:N or mps"),
    ],
)
def test_bad_arguments_are_refused_at_parse_time(two_photos, tmp_path, capsys, extra, expected):
    with _Clock(), pytest.raises(SystemExit) as info:
        _reconstruct(two_photos, tmp_path / "out", *extra)
    assert info.value.code == 2
    assert expected in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_cuda_is_checked_up_front(two_photos, tmp_path, capsys):
    from mono3r.cli import _device

    if torch.cuda.is_available():
        assert _device("cuda") == "cuda"
        return
    with pytest.raises(SystemExit):
        _reconstruct(two_photos, tmp_path / "out", "--device", "cuda")
    assert "sees no CUDA device" in capsys.readouterr().err


def test_unexpected_errors_are_short_and_debug_shows_them(two_photos, tmp_path, capsys, monkeypatch):
    import mono3r.multiview

    def boom(*a, **k):
        raise KeyError("internal")

    monkeypatch.setattr(mono3r.multiview, "reconstruct", boom)
    assert _reconstruct(two_photos, tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert "unexpected KeyError" in err and "report" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()
    with pytest.raises(KeyError):
        main(["--debug", "reconstruct", str(two_photos), "--out", str(tmp_path / "out"), "--quiet"])


def test_names_with_spaces_stay_whole_in_the_binary_colmap_model(two_photos, tmp_path):
    import pycolmap

    src = tmp_path / "src"
    src.mkdir()
    for k in range(2):
        shutil.copy(two_photos / f"view{k}.png", src / f"fötö {k}.png")
    out = tmp_path / "out"
    with pytest.warns(UserWarning, match="cannot hold image names with spaces"):
        assert _reconstruct(src, out, "--min-conf", "1") == 0
    rec = pycolmap.Reconstruction(str(out / "colmap"))
    assert sorted(im.name for im in rec.images.values()) == ["fötö 0.png", "fötö 1.png"]


def test_every_option_has_help():
    import argparse

    from mono3r.cli import build_parser

    (commands,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    missing = [
        f"{name} {a.dest}"
        for name, sub in commands.choices.items()
        for a in sub._actions
        if a.dest != "help" and not a.help
    ]
    assert not missing, missing
