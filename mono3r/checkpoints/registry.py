"""Checkpoints shipped inside the package, by name.

``mono3r-mini`` is the default model of every command and API that takes a checkpoint: all
parts (pairwise, monocular, refiner) trained from scratch on ``mono3r.data.synthetic`` scenes
(``docs/model_card.md``). ``dust3r-mini`` is its fair pairwise-only baseline: the same pairwise
pretraining, fine-tuned with the same budget without the monocular branch and refiner.
Wherever a checkpoint path is accepted, these names mean the shipped files.
"""

from __future__ import annotations

from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
SHIPPED = {
    "mono3r-mini": "mono3r-mini.safetensors",
    "dust3r-mini": "dust3r-mini.safetensors",
}
DEFAULT_MODEL = "mono3r-mini"


def is_shipped_name(path) -> bool:
    return isinstance(path, str) and path in SHIPPED


def resolve_checkpoint(path) -> Path:
    """A shipped model's name -> its file in the package; any other path unchanged."""
    if not is_shipped_name(path):
        return Path(path)
    file = WEIGHTS_DIR / SHIPPED[path]
    if not file.is_file():
        from .errors import CheckpointError

        raise CheckpointError(file, f"the shipped model {path!r} is missing from this installation (reinstall mono3r)")
    return file
