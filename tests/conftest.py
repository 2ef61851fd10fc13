"""Shared test configuration. The parity data location is defined here and nowhere else."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
PARITY = REPO_ROOT.parent / "shared" / "parity"


def pytest_sessionstart(session):
    if not PARITY.is_dir():
        raise pytest.UsageError(
            f"parity data not found at {PARITY}: the parity tests need ../shared/parity beside the checkout"
        )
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
