"""The parity vectors, stored in the repository (``tests/data/parity``) in a compact form that
rebuilds the original files byte for byte, each checked against its SHA-256.

    python tests/parity_data.py pack SRC     # SRC: the upstream-written folder (../shared/parity)
    python tests/parity_data.py build        # rebuild into tests/.parity_build/ and verify

Float32 tensor data is stored byte-shuffled (all first bytes of each value, then all second
bytes, ...) before xz compression: exponent bytes repeat and compress well where interleaved
ones do not (about 40 % smaller on the vectors). How each original file is stored:

- ``copy``: as it is (PNGs, small JSON and npz files);
- ``segments``: one xz stream of the file's bytes, where the listed ``[start, end, kind]``
  ranges are tensor data (``shuffle4``: byte-shuffled float32; ``u8img``: a float32 image that
  ``(u / 255 - 0.5) / 0.5`` makes from uint8 values, stored as those values);
- ``safetensors_from_pth``: a Hugging Face ``model.safetensors`` whose tensors are those of an
  official ``.pth`` in the same set: only its header is stored.

Intermediates are kept where they add coverage, outputs everywhere (:data:`TRIM`): every
kind of intermediate is still compared on at least one input, every output on every input. A
trimmed file is rebuilt as a new safetensors file (``trimmed`` in the manifest: the original's
SHA-256, the rule and how many tensors were left out); every other file is the original.
"""

from __future__ import annotations

import hashlib
import json
import lzma
import os
import shutil
import struct
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DATA = HERE / "data" / "parity"
BUILD = HERE / ".parity_build"
_XZ = {"preset": 9 | lzma.PRESET_EXTREME}


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _shuffle(b: bytes, n: int) -> bytes:
    m = len(b) // n * n
    return np.frombuffer(b[:m], np.uint8).reshape(-1, n).T.tobytes() + b[m:]


def _unshuffle(b: bytes, n: int) -> bytes:
    m = len(b) // n * n
    return np.frombuffer(b[:m], np.uint8).reshape(n, -1).T.tobytes() + b[m:]


def _u8img_encode(b: bytes) -> bytes | None:
    x = np.frombuffer(b, np.float32)
    u = np.round((x * 0.5 + 0.5) * 255).clip(0, 255).astype(np.uint8)
    return u.tobytes() if _u8img_decode(u.tobytes()) == b else None


def _u8img_decode(b: bytes) -> bytes:
    u = np.frombuffer(b, np.uint8).astype(np.float32)
    return ((u / np.float32(255) - np.float32(0.5)) / np.float32(0.5)).astype(np.float32).tobytes()


# --- packing (run once, from the upstream-written folder) -----------------------------------------


def _safetensors_segments(raw: bytes, image_keys: bool) -> list[list]:
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8 : 8 + n])
    base = 8 + n
    segs = []
    for name, info in header.items():
        if name == "__metadata__":
            continue
        a, b = (base + o for o in info["data_offsets"])
        kind = "raw"
        if info["dtype"] == "F32":
            kind = "u8img" if image_keys and name.endswith("/img") and _u8img_encode(raw[a:b]) else "shuffle4"
        segs.append([a, b, kind])
    return sorted(segs)


def _torchzip_segments(path: Path, raw: bytes) -> list[list]:
    segs = []
    with zipfile.ZipFile(path) as z:
        for info in z.infolist():
            if "/data/" not in info.filename or info.compress_type != zipfile.ZIP_STORED:
                continue
            name_len, extra_len = struct.unpack("<HH", raw[info.header_offset + 26 : info.header_offset + 30])
            start = info.header_offset + 30 + name_len + extra_len
            segs.append([start, start + info.file_size, "shuffle4"])
    return sorted(segs)


def _encode(raw: bytes, segs: list[list]) -> bytes:
    out, pos = [], 0
    for a, b, kind in segs:
        out.append(raw[pos:a])
        chunk = raw[a:b]
        out.append(_shuffle(chunk, 4) if kind == "shuffle4" else _u8img_encode(chunk) if kind == "u8img" else chunk)
        pos = b
    out.append(raw[pos:])
    return lzma.compress(b"".join(out), **_XZ)


_MOGE_V1_A_ONLY = ("head.upsample_blocks.0.0", "head.upsample_blocks.0.1", "head.upsample_blocks.1.0")

# file -> (rule, keep(key)): which intermediates a file keeps (see the module docstring).
TRIM = {
    "dust3r/vectors/tiny_dpt_vectors.safetensors": (
        "intermediates of case 'sq' only; the other cases compare the four outputs",
        lambda k: "/inter/" not in k or k.startswith("sq/"),
    ),
    "dust3r/vectors/tiny_linear_vectors.safetensors": (
        "intermediates of case 'sq' only; the other cases compare the four outputs",
        lambda k: "/inter/" not in k or k.startswith("sq/"),
    ),
    "moge/tiny_v1/vectors.safetensors": (
        "intermediates of image 'L' (every layer), and of 'A' the head sub-blocks 'L' has no vectors of",
        lambda k: (
            "/inter/" not in k or "/inter/L/" in k or ("/inter/A/" in k and k.split("/")[3].startswith(_MOGE_V1_A_ONLY))
        ),
    ),
    "moge/tiny_v2/vectors.safetensors": (
        "intermediates of image 'L' only (a superset of the layers stored for 'A' and 'P')",
        lambda k: "/inter/" not in k or "/inter/L/" in k,
    ),
}


def _trimmed(raw: bytes, keep) -> tuple[bytes, int]:
    from safetensors import safe_open
    from safetensors.numpy import save

    with tempfile.NamedTemporaryFile(suffix=".safetensors") as f:
        f.write(raw)
        f.flush()
        with safe_open(f.name, "np") as g:
            meta = g.metadata()
            keys = list(g.keys())
            tensors = {k: g.get_tensor(k) for k in keys if keep(k)}
    return save(tensors, metadata=meta), len(keys) - len(tensors)


def pack(src: Path, dst: Path = DATA, skip: dict[str, str] | None = None) -> dict:
    """Store every file of ``src`` (but ``skip``: path -> reason) under ``dst``; returns the manifest."""
    skip = skip or {}
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    files: dict[str, dict] = {}
    pth_of_hf = {}
    for p in sorted(q for q in src.rglob("*") if q.is_file()):
        rel = p.relative_to(src).as_posix()
        if rel in skip:
            continue
        raw = p.read_bytes()
        entry: dict = {}
        if rel in TRIM:
            rule, keep = TRIM[rel]
            original = _sha(raw)
            raw, dropped = _trimmed(raw, keep)
            entry["trimmed"] = {"from_sha256": original, "rule": rule, "tensors_left_out": dropped}
        entry.update(sha256=_sha(raw), size=len(raw))
        if rel.endswith("_hf/model.safetensors"):
            pth = rel.replace("_hf/model.safetensors", ".pth")
            if (src / pth).is_file():
                pth_of_hf[rel] = pth
                n = struct.unpack("<Q", raw[:8])[0]
                entry.update(how="safetensors_from_pth", pth=pth, stored=rel + ".header")
                (dst / entry["stored"]).parent.mkdir(parents=True, exist_ok=True)
                (dst / entry["stored"]).write_bytes(raw[: 8 + n])
                files[rel] = entry
                continue
        segs = None
        if p.suffix == ".safetensors":
            segs = _safetensors_segments(raw, image_keys="preprocess" in rel)
        elif p.suffix in (".pth", ".pt") and raw[:2] == b"PK":
            segs = _torchzip_segments(p, raw)
        if segs is None and (p.suffix in (".png", ".npz") or len(raw) < 64_000):
            entry.update(how="copy", stored=rel)
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            (dst / rel).write_bytes(raw)
        else:
            entry.update(how="segments", segments=segs or [], stored=rel + ".xz")
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            (dst / entry["stored"]).write_bytes(_encode(raw, segs or []))
        files[rel] = entry
    manifest = {
        "about": "the parity vectors of ../shared/parity, stored compactly; tests/parity_data.py rebuilds them",
        "files": files,
        "skipped": skip,
    }
    (dst / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True))
    return manifest


# --- building (each test session) -----------------------------------------------------------------


def _decode(blob: bytes, segs: list[list]) -> bytes:
    data = lzma.decompress(blob)
    out, pos, rpos = [], 0, 0
    for a, b, kind in segs:
        out.append(data[rpos : rpos + (a - pos)])
        rpos += a - pos
        n = b - a
        if kind == "u8img":
            out.append(_u8img_decode(data[rpos : rpos + n // 4]))
            rpos += n // 4
        else:
            chunk = data[rpos : rpos + n]
            out.append(_unshuffle(chunk, 4) if kind == "shuffle4" else chunk)
            rpos += n
        pos = b
    out.append(data[rpos:])
    return b"".join(out)


def _safetensors_from_pth(header: bytes, pth: Path) -> bytes:
    import argparse

    import torch

    with torch.serialization.safe_globals([argparse.Namespace]):
        state = torch.load(pth, map_location="cpu", weights_only=True)["model"]
    n = struct.unpack("<Q", header[:8])[0]
    tensors = sorted(
        (info["data_offsets"], name) for name, info in json.loads(header[8 : 8 + n]).items() if name != "__metadata__"
    )
    return header + b"".join(state[name].contiguous().numpy().tobytes() for _, name in tensors)


def build(data: Path = DATA, cache: Path = BUILD) -> Path:
    """The original files, rebuilt under ``cache/<manifest hash>/`` (once; shared by concurrent
    sessions through an atomic rename) and each checked against its SHA-256."""
    manifest_bytes = (data / "manifest.json").read_bytes()
    target = cache / _sha(manifest_bytes)[:16]
    if (target / ".complete").is_file():
        return target
    files = json.loads(manifest_bytes)["files"]
    cache.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".build-", dir=cache))
    try:
        order = sorted(files, key=lambda r: files[r]["how"] == "safetensors_from_pth")  # .pth files first
        for rel in order:
            e = files[rel]
            stored = data / e["stored"]
            if e["how"] == "copy":
                raw = stored.read_bytes()
            elif e["how"] == "segments":
                raw = _decode(stored.read_bytes(), e["segments"])
            else:
                raw = _safetensors_from_pth(stored.read_bytes(), tmp / e["pth"])
            if len(raw) != e["size"] or _sha(raw) != e["sha256"]:
                raise RuntimeError(f"parity data: {rel} rebuilt from {stored} does not match its SHA-256")
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / rel).write_bytes(raw)
        (tmp / ".complete").write_text("")
        try:
            os.rename(tmp, target)
        except OSError:  # another session finished first
            if not (target / ".complete").is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target


if __name__ == "__main__":
    if sys.argv[1:2] == ["pack"]:
        m = pack(Path(sys.argv[2]))
        total = sum(p.stat().st_size for p in DATA.rglob("*") if p.is_file())
        orig = sum(e["size"] for e in m["files"].values())
        print(f"{len(m['files'])} files, {orig / 1e6:.1f} MB -> {total / 1e6:.1f} MB stored in {DATA}")
    elif sys.argv[1:2] == ["build"]:
        print(build())
    else:
        raise SystemExit(__doc__)
