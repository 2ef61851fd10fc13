"""Shared test configuration. The parity data location is defined here and nowhere else.

The parity vectors live in the repository (``tests/data/parity``, see ``tests/parity_data.py``);
each session rebuilds the original files once into ``tests/.parity_build/`` and checks every
SHA-256, so a missing or damaged vector fails the whole run before any test.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from parity_data import DATA, build

REPO_ROOT = Path(__file__).resolve().parents[1]

# a pairwise network small enough to train a few steps in a test (32 x 32 images, linear head)
TINY_PAIRWISE = dict(
    img_size=(32, 32),
    patch_size=8,
    enc_embed_dim=32,
    enc_depth=2,
    enc_num_heads=2,
    dec_embed_dim=32,
    dec_depth=2,
    dec_num_heads=2,
    head_type="linear",
)
PARITY = Path()  # set by pytest_sessionstart


def pytest_sessionstart(session):
    global PARITY
    if not (DATA / "manifest.json").is_file():
        raise pytest.UsageError(f"parity data not found at {DATA}: the parity tests cannot run without it")
    try:
        PARITY = build()
    except (OSError, RuntimeError, ValueError) as e:
        raise pytest.UsageError(f"parity data in {DATA} could not be rebuilt: {e}") from None
    torch.set_num_threads(2)


def parity_file(*parts: str) -> Path:
    """Path to a parity file; a missing file fails loudly instead of skipping."""
    p = PARITY.joinpath(*parts)
    if not p.exists():
        pytest.fail(f"parity file missing: {p}")
    return p


def tiny_checkpoints() -> dict[str, Path]:
    """The tiny parity DUSt3R (DPT head) and MoGe v1 checkpoints, as ``Mono3R.from_checkpoints`` kwargs."""
    return {
        "pairwise": parity_file("dust3r", "models", "tiny_dpt.pth"),
        "monocular": parity_file("moge", "tiny_v1", "model.pt"),
    }


def tiny_checkpoint_args() -> list[str]:
    """The same two checkpoints as ``--checkpoint PATH --mono PATH`` command-line arguments."""
    paths = tiny_checkpoints()
    return ["--checkpoint", str(paths["pairwise"]), "--mono", str(paths["monocular"])]


def assert_close_rel(actual: torch.Tensor, ref: torch.Tensor, rel: float = 1e-4, name: str = ""):
    """``max|a - b| <= rel * max|ref|`` (the parity README's per-tensor criterion)."""
    assert tuple(actual.shape) == tuple(ref.shape), f"{name}: shape {tuple(actual.shape)} != {tuple(ref.shape)}"
    actual, ref = actual.double(), ref.double()
    err = (actual - ref).abs().max().item()
    scale = max(ref.abs().max().item(), 1e-12)
    assert err <= rel * scale, f"{name}: max|a-b| = {err:.3g} > {rel} * {scale:.3g}"
