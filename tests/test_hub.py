"""Released weights by Hugging Face repo id or alias, against a local fake hub cache laid out
like the real one (``models--OWNER--NAME/{refs,snapshots,blobs}``); no network is touched."""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import pytest
import torch
from conftest import parity_file

from mono3r.checkpoints import CheckpointError, load_monocular, load_pairwise
from mono3r.checkpoints.registry import HUB_ALIASES, hub_files, hub_repo
from mono3r.cli import main


def _add_repo(cache: Path, repo: str, files: dict[str, Path]) -> None:
    root = cache / ("models--" + repo.replace("/", "--"))
    commit = hashlib.sha1(repo.encode()).hexdigest()
    (root / "refs").mkdir(parents=True)
    (root / "refs" / "main").write_text(commit)
    snap = root / "snapshots" / commit
    snap.mkdir(parents=True)
    (root / "blobs").mkdir()
    for name, src in files.items():
        blob = root / "blobs" / hashlib.sha256(src.read_bytes()).hexdigest()
        shutil.copyfile(src, blob)
        os.symlink(os.path.relpath(blob, snap), snap / name)


@pytest.fixture
def offline_hub(tmp_path, monkeypatch):
    from huggingface_hub import constants

    cache = tmp_path / "hub"
    hf = parity_file("dust3r", "models", "tiny_dpt_hf")
    _add_repo(
        cache,
        "naver/DUSt3R_ViTLarge_BaseDecoder_512_dpt",
        {"config.json": hf / "config.json", "model.safetensors": hf / "model.safetensors"},
    )
    _add_repo(cache, "Ruicheng/moge-vitl", {"model.pt": parity_file("moge", "tiny_v1", "model.pt")})
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    return cache


def test_repo_ids_and_aliases_load_from_the_cache(offline_hub):
    ref = load_pairwise(parity_file("dust3r", "models", "tiny_dpt_hf"))
    for name in ("naver/DUSt3R_ViTLarge_BaseDecoder_512_dpt", "dust3r-512-dpt"):
        net = load_pairwise(name)
        assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), ref.state_dict().values()))
    mono = load_monocular("moge-v1-vitl")
    assert mono.version == 1
    assert main(["info", "dust3r-512-dpt"]) == 0


def test_offline_miss_says_what_to_download(offline_hub):
    with pytest.raises(CheckpointError) as info:
        load_pairwise("dust3r-224-linear")
    msg = str(info.value)
    assert "not in the Hugging Face cache" in msg and "HF_HUB_OFFLINE is set" in msg
    assert "hf download naver/DUSt3R_ViTLarge_BaseDecoder_224_linear config.json model.safetensors" in msg
    with pytest.raises(CheckpointError, match="hf download Ruicheng/moge-2-vitl model.pt"):
        load_monocular("moge-v2-vitl")


def test_names_map_to_the_released_files(tmp_path, monkeypatch):
    assert hub_files(HUB_ALIASES["moge-v2-vits-normal"]) == ("model.pt",)
    assert hub_files(HUB_ALIASES["dust3r-224-linear"]) == ("config.json", "model.safetensors")
    assert hub_repo("dust3r-512-linear") == "naver/DUSt3R_ViTLarge_BaseDecoder_512_linear"
    assert hub_repo("mono3r-mini") is None and hub_repo("model.pth") is None
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs" / "model.pt").mkdir(parents=True)
    assert hub_repo("runs/model.pt") is None  # an existing local path stays a path
    assert hub_repo("owner/repo") == "owner/repo"
