"""Image loading reproduces upstream's ``load_images`` and rejects bad files clearly."""

from __future__ import annotations

import json

import numpy as np
import PIL.Image
import pytest
import torch
from conftest import parity_file
from safetensors.torch import load_file

from mono3r.io import ImageLoadError, load_images


@pytest.mark.parametrize("size", [224, 512])
def test_load_images_matches_upstream(size):
    meta = json.loads(parity_file("dust3r", "preprocess", "load_images_vectors.json").read_text())
    ref = load_file(str(parity_file("dust3r", "preprocess", "load_images_vectors.safetensors")))
    paths = [parity_file("dust3r", "preprocess", "images", n) for n in meta["image_order"]]
    views = load_images(paths, size=size)
    assert len(views) == 6
    for i, (v, name) in enumerate(zip(views, meta["image_order"])):
        stem = name[:-4]
        assert torch.equal(v.img, ref[f"size{size}/{stem}/img"]), name
        assert torch.equal(v.true_shape, ref[f"size{size}/{stem}/true_shape"]), name
        assert v["idx"] == i and v.instance == str(i)


def test_folder_input_is_sorted(tmp_path):
    for n in ("b.png", "a.jpg", "notes.txt"):
        p = tmp_path / n
        if n.endswith("txt"):
            p.write_text("x")
        else:
            PIL.Image.new("RGB", (64, 48), (10, 20, 30)).save(p)
    views = load_images(tmp_path, size=224)
    assert [v.name for v in views] == ["a.jpg", "b.png"]


def test_16bit_image_is_scaled_not_clipped(tmp_path):
    a = (np.linspace(0, 65535, 64 * 64).reshape(64, 64)).astype(np.uint16)
    p = tmp_path / "d16.png"
    PIL.Image.fromarray(a).save(p)
    v = load_images([p], size=224)[0]
    assert v.img.min() < -0.9 and v.img.max() > 0.9  # full range, not saturated to white


def test_bad_files_name_the_file(tmp_path):
    empty = tmp_path / "empty.jpg"
    empty.write_bytes(b"")
    with pytest.raises(ImageLoadError, match="empty.jpg.*empty"):
        load_images([empty])
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not an image at all")
    with pytest.raises(ImageLoadError, match="junk.png"):
        load_images([junk])
    with pytest.raises(ImageLoadError, match="missing.png"):
        load_images([tmp_path / "missing.png"])
    with pytest.raises(ImageLoadError, match="no images"):
        (tmp_path / "sub").mkdir()
        load_images(tmp_path / "sub")
