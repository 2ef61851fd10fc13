"""An on-disk cache of one :func:`~mono3r.multiview.run_pairs` call, so a long run that is
killed resumes where it stopped (``mono3r reconstruct --cache DIR``).

Layout of ``DIR``:
- ``manifest.json``: what the run is (a fingerprint of the images, the model, the network size,
  the compute and storage precisions, the pair graph). A cache made for other inputs is refused,
  naming what differs, instead of mixing two runs.
- ``encodings.safetensors``: every image's pairwise encoding and, for Mono3R, its monocular
  prediction; written once, after all images are encoded.
- ``pairs/{pts1,pts2,conf1,conf2}.npy``: the pair predictions as ``.npy`` files opened memory-mapped,
  written batch by batch; ``pairs/edges.npy`` the pair list; ``pairs/done.npy`` one byte per pair,
  set only after that batch's rows are flushed to disk, so a kill never leaves a half-written
  pair marked done.
A finished cache recomputes nothing; its predictions are read from the mapped files.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from ..checkpoints.state_dict import atomic_write
from ..models import MonoPrediction, PairwiseEncoding

CACHE_VERSION = 1
_FIELDS = ("pts1", "pts2", "conf1", "conf2")


def tensor_digest(t: torch.Tensor) -> str:
    """SHA-256 of a tensor's dtype, shape and bytes (the images' part of the fingerprint)."""
    h = hashlib.sha256(f"{t.dtype}{tuple(t.shape)}".encode())
    h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def module_digest(model: torch.nn.Module) -> str:
    """SHA-256 over a module's state (names, shapes, dtypes, bytes): the identity of a model
    that has no file, or whose file may have been retrained under the same name."""
    h = hashlib.sha256()
    for k, v in model.state_dict().items():
        h.update(f"{k}{tuple(v.shape)}{v.dtype}".encode())
        h.update(v.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def file_identity(path) -> str:
    """Name, size and SHA-256 of the first and last MiB of a checkpoint file (or of every file of a
    checkpoint folder): cheap, and any retrained weights change it."""
    path = Path(path)
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    h = hashlib.sha256()
    for f in files:
        size = f.stat().st_size
        h.update(f"{f.name}:{size}".encode())
        with open(f, "rb") as fh:
            h.update(fh.read(1 << 20))
            if size > 2 << 20:
                fh.seek(-(1 << 20), 2)
                h.update(fh.read())
    return h.hexdigest()


class InferenceCache:
    """The cache folder of one run. ``fingerprint``: JSON-able facts that define the run (keys
    such as ``images``, ``model``, ``size``, ``dtype``, ``pair_dtype``, ``graph``)."""

    def __init__(self, folder, fingerprint: dict):
        self.folder = Path(folder)
        self.fingerprint = {"version": CACHE_VERSION, **fingerprint}
        manifest = self.folder / "manifest.json"
        if self.folder.exists() and not self.folder.is_dir():
            raise ValueError(f"--cache {self.folder}: exists and is not a folder")
        if manifest.is_file():
            try:
                old = json.loads(manifest.read_text())
            except json.JSONDecodeError as e:
                raise ValueError(f"--cache {self.folder}: manifest.json is not JSON ({e}); remove the folder") from None
            differ = sorted(k for k in set(old) | set(self.fingerprint) if old.get(k) != self.fingerprint.get(k))
            if differ:
                raise ValueError(
                    f"--cache {self.folder} was made for other inputs ({', '.join(differ)} differ); "
                    "use another folder or remove this one"
                )
        else:
            self.folder.mkdir(parents=True, exist_ok=True)
            atomic_write(manifest, lambda t: Path(t).write_text(json.dumps(self.fingerprint, indent=1)))
        self._arrays: dict[str, np.memmap] | None = None

    # ---------------------------------------------------------------- per image
    @property
    def _encodings_path(self) -> Path:
        return self.folder / "encodings.safetensors"

    def load_encodings(self) -> tuple[PairwiseEncoding, MonoPrediction | None] | None:
        """The stored encodings (and monocular predictions), or None when not written yet."""
        if not self._encodings_path.is_file():
            return None
        t = load_file(self._encodings_path)
        meta = json.loads(t.pop("__meta__").numpy().tobytes().decode())
        enc = PairwiseEncoding(
            t["tokens"], t["positions"], t["true_shape"], tuple(meta["image_hw"]), t.get("transposed"), t.get("side")
        )
        mono = MonoPrediction(t["mono_points"], t["mono_valid"], t["mono_feature"]) if "mono_points" in t else None
        return enc, mono

    def save_encodings(self, enc: PairwiseEncoding, mono: MonoPrediction | None) -> None:
        t = {"tokens": enc.tokens, "positions": enc.positions, "true_shape": enc.true_shape}
        if enc.transposed is not None:
            t["transposed"] = enc.transposed
        if enc.side is not None:
            t["side"] = enc.side
        if mono is not None:
            t |= {"mono_points": mono.points, "mono_valid": mono.valid, "mono_feature": mono.feature}
        meta = json.dumps({"image_hw": list(enc.image_hw)}).encode()
        t["__meta__"] = torch.frombuffer(bytearray(meta), dtype=torch.uint8)
        t = {k: v.detach().cpu().contiguous() for k, v in t.items()}
        atomic_write(self._encodings_path, lambda tmp: save_file(t, tmp))

    # ---------------------------------------------------------------- per pair
    def open_pairs(self, edges: list[tuple[int, int]], h: int, w: int, dtype: torch.dtype) -> dict[str, torch.Tensor]:
        """Tensors over the memory-mapped prediction files (created, or reopened to resume) and
        the done flags ``(E,)`` uint8. A cache whose stored pair list differs is refused."""
        d = self.folder / "pairs"
        d.mkdir(exist_ok=True)
        np_dtype = {torch.float32: np.float32, torch.float16: np.float16}[dtype]
        edges_np = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        shapes = {"pts1": (len(edges), h, w, 3), "pts2": (len(edges), h, w, 3), "conf1": (len(edges), h, w)}
        shapes["conf2"] = shapes["conf1"]
        done_path = d / "done.npy"
        if done_path.is_file():
            old = np.load(d / "edges.npy")
            if not np.array_equal(old, edges_np):
                raise ValueError(f"--cache {self.folder}: its pair list differs from this run's; remove the folder")
            arrays = {k: np.lib.format.open_memmap(d / f"{k}.npy", mode="r+") for k in _FIELDS}
            for k in _FIELDS:
                if arrays[k].shape != shapes[k] or arrays[k].dtype != np_dtype:
                    raise ValueError(
                        f"--cache {self.folder}: pairs/{k}.npy holds {arrays[k].dtype} {arrays[k].shape}, "
                        f"not {np.dtype(np_dtype)} {shapes[k]}"
                    )
            done = np.lib.format.open_memmap(done_path, mode="r+")
        else:
            with open(d / "edges.npy.tmp", "wb") as f:
                np.save(f, edges_np)
            (d / "edges.npy.tmp").replace(d / "edges.npy")
            arrays = {
                k: np.lib.format.open_memmap(d / f"{k}.npy", mode="w+", dtype=np_dtype, shape=shapes[k])
                for k in _FIELDS
            }
            # The flags file appears last: before it exists, nothing of the pairs counts as written.
            done = np.lib.format.open_memmap(d / "done.npy.tmp", mode="w+", dtype=np.uint8, shape=(len(edges),))
            done.flush()
            (d / "done.npy.tmp").replace(done_path)
        self._arrays = {**arrays, "done": done}
        return {k: torch.from_numpy(v) for k, v in self._arrays.items()}

    def mark_done(self, start: int, stop: int) -> None:
        """Flush the prediction rows ``start:stop`` to disk, then set their done flags."""
        for k in _FIELDS:
            self._arrays[k].flush()
        self._arrays["done"][start:stop] = 1
        self._arrays["done"].flush()
