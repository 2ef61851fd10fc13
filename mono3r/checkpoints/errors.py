"""Errors and the one safe ``torch.load`` used by every checkpoint reader."""

from __future__ import annotations

import argparse
import pickle
import zipfile
from pathlib import Path

import torch


class CheckpointError(ValueError):
    """A checkpoint could not be read or does not fit the architecture; names the file."""

    def __init__(self, path, message: str):
        self.path = str(path)
        super().__init__(f"{path}: {message}")


def safe_torch_load(path: str | Path) -> dict:
    """``torch.load`` with ``weights_only=True``; only ``argparse.Namespace`` is allow-listed
    (official DUSt3R files pickle their training args as one). Anything else that would need
    code to unpickle is refused."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such file")
    if path.stat().st_size == 0:
        raise CheckpointError(path, "file is empty")
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            obj = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except pickle.UnpicklingError as e:
        raise CheckpointError(path, f"refused: the pickle references objects outside the allow-list ({e})") from None
    except (RuntimeError, zipfile.BadZipFile, EOFError, OSError) as e:
        raise CheckpointError(path, f"not a readable torch checkpoint (truncated or corrupt?): {e}") from None
    if not isinstance(obj, dict):
        raise CheckpointError(path, f"expected a dict at the top level, found {type(obj).__name__}")
    return obj
