"""Strict, explained state-dict loading shared by every checkpoint reader."""

from __future__ import annotations

import contextlib
import contextvars
import hashlib
import json
import os
import tempfile
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from .errors import CheckpointError
from .validate import excerpt

OUR_FORMAT_KEY = "mono3r"
NO_TENSORS = "\0"  # a prefix no tensor name has: read_safetensors returns the header only


def alias_groups(model: nn.Module) -> dict[str, str]:
    """``alias name -> canonical name`` for parameters/buffers registered under several names."""
    first: dict[int, str] = {}
    aliases: dict[str, str] = {}
    for name, t in list(model.named_parameters(remove_duplicate=False)) + list(
        model.named_buffers(remove_duplicate=False)
    ):
        key = id(t)
        if key in first:
            aliases[name] = first[key]
        else:
            first[key] = name
    return aliases


def _short(keys, n: int = 12) -> str:
    keys = sorted(keys)
    more = f" ... (+{len(keys) - n} more)" if len(keys) > n else ""
    return ", ".join(keys[:n]) + more


_ALLOW_NONFINITE: contextvars.ContextVar[bool] = contextvars.ContextVar("allow_nonfinite", default=False)


@contextlib.contextmanager
def allow_nonfinite_weights(allow: bool = True):
    """Within this context, NaN / inf weights load (for forensics, ``--allow-nonfinite``)
    instead of being refused by :func:`check_tensors`."""
    token = _ALLOW_NONFINITE.set(allow)
    try:
        yield
    finally:
        _ALLOW_NONFINITE.reset(token)


def check_tensors(path, state) -> None:
    """Every entry of a state dict is a real floating-point (or integer buffer) tensor with
    finite values, checked once at load; the error names the file and the key."""
    if not isinstance(state, dict):
        raise CheckpointError(path, f"the weights are a {type(state).__name__}, expected a dict of tensors")
    allow_nonfinite = _ALLOW_NONFINITE.get()
    for k, v in state.items():
        name = excerpt(k)
        if not isinstance(k, str):
            raise CheckpointError(path, f"weight key {name} is not a string")
        if not isinstance(v, torch.Tensor):
            raise CheckpointError(path, f"weight {name} is a {type(v).__name__}, expected a tensor")
        if v.is_complex() or v.dtype == torch.bool:
            raise CheckpointError(path, f"weight {name} has dtype {v.dtype}, expected floating point")
        if v.is_floating_point() and not allow_nonfinite and v.numel() and not bool(torch.isfinite(v).all()):
            bad = int((~torch.isfinite(v)).sum())
            raise CheckpointError(
                path,
                f"weight {name} holds {bad} NaN/inf value(s) of {v.numel()} (a corrupt or diverged checkpoint; "
                "--allow-nonfinite loads it anyway)",
            )


def load_strict(path, model: nn.Module, state: dict[str, torch.Tensor]) -> nn.Module:
    """Load ``state`` into ``model`` (possibly on the meta device) or raise a CheckpointError that
    names the file and every missing, unexpected or mis-shaped key. Aliased tensors may appear
    under either name; when both appear they must be equal. Entries are checked first
    (:func:`check_tensors`); integer tensors are accepted only where the model has integer
    buffers, and floating-point ones are cast to the model's dtype."""
    check_tensors(path, state)
    state = dict(state)
    aliases = alias_groups(model)
    for alias, canon in aliases.items():
        if alias in state and canon in state:
            a, c = state[alias], state[canon]
            if a.shape != c.shape or not torch.equal(a, c):
                raise CheckpointError(path, f"{alias!r} and {canon!r} name one tensor but differ in the file")
        elif alias in state:
            state[canon] = state[alias]
        elif canon in state:
            state[alias] = state[canon]
    expected = model.state_dict(keep_vars=True)
    missing = set(expected) - set(state)
    unexpected = set(state) - set(expected)
    problems = []
    if missing:
        problems.append(f"missing keys: {_short(missing)}")
    if unexpected:
        problems.append(f"unexpected keys: {_short(unexpected)}")
    bad = [
        f"{k} (file {tuple(state[k].shape)}, model {tuple(v.shape)})"
        for k, v in expected.items()
        if k in state and tuple(state[k].shape) != tuple(v.shape)
    ]
    if bad:
        problems.append(f"shape mismatch: {_short(bad)}")
    if problems:
        raise CheckpointError(path, "does not fit the architecture; " + "; ".join(problems))
    for k, v in state.items():
        if v.is_floating_point() != expected[k].is_floating_point():
            raise CheckpointError(
                path, f"weight {excerpt(k)} has dtype {v.dtype}, expected one like the model's {expected[k].dtype}"
            )
    ref = expected
    state = {k: (v.to(ref[k].dtype) if v.is_floating_point() else v) for k, v in state.items()}
    model.load_state_dict(state, strict=True, assign=True)
    return model


def read_safetensors(path, prefix: str | None = None) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Tensors and header metadata of a ``.safetensors`` file; with ``prefix``, only the tensors
    whose names start with it (read selectively, the rest never leaves the disk), prefix removed."""
    from .registry import resolve_checkpoint

    path = resolve_checkpoint(path)
    if not path.is_file():
        raise CheckpointError(path, "no such file")
    try:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            if prefix is not None:
                keys = [k for k in f.keys() if k.startswith(prefix)]
                return {k[len(prefix) :]: f.get_tensor(k) for k in keys}, meta
        return load_file(str(path)), meta
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(path, f"not a readable safetensors file (truncated or corrupt?): {e}") from None


_ST_DTYPES = {"F64": torch.float64, "F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16}


def safetensors_meta_state(path) -> dict[str, torch.Tensor]:
    """The tensors of a ``.safetensors`` file as meta tensors (names, shapes, dtypes) read from
    its header alone: no tensor data leaves the disk."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            out = {}
            for k in f.keys():
                sl = f.get_slice(k)
                out[k] = torch.empty(sl.get_shape(), dtype=_ST_DTYPES.get(sl.get_dtype(), torch.int64), device="meta")
            return out
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(path, f"not a readable safetensors file (truncated or corrupt?): {e}") from None


def atomic_write(path, write) -> Path:
    """Call ``write(tmp_path)`` then rename onto ``path``, so no half-written file is ever left."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the usual file mode
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def save_ours(
    path,
    model: nn.Module,
    kind: str,
    config: dict,
    recipe: dict | None = None,
    dtype: torch.dtype | None = None,
    base: dict | None = None,
) -> Path:
    """Our format: one ``.safetensors`` file, unique tensors only, with ``{"kind", "config"}``
    JSON in the header metadata under ``"mono3r"`` (and ``"recipe"``: how the weights were
    made, shown by ``mono3r info``). ``dtype``: store floating-point tensors in it (e.g. float16
    for shipping; loading casts back to the model's dtype). ``base``: ``{"name": shipped model,
    "prefix": its tensor prefix}`` to store only the tensors that differ from it."""
    aliases = alias_groups(model)
    tensors = {}
    for k, v in model.state_dict().items():
        if k not in aliases:
            v = v.detach().cpu()
            tensors[k] = (v.to(dtype) if dtype is not None and v.is_floating_point() else v).contiguous()
    info = {"kind": kind, "format_version": 1, "config": config}
    if recipe is not None:
        info["recipe"] = recipe
    if base is not None:
        # Store only the tensors that differ from the shipped base model's (see _with_base).
        ref, _ = read_safetensors(_base_file(path, base), base["prefix"])
        tensors = {k: v for k, v in tensors.items() if k not in ref or not torch.equal(ref[k].to(v.dtype), v)}
        info["base"] = {**base, "sha256": _shared_digest(ref, tensors)}
    meta = {OUR_FORMAT_KEY: json.dumps(info)}
    return atomic_write(path, lambda tmp: save_file(tensors, tmp, metadata=meta))


def ours_recipe(path) -> dict | None:
    """The ``recipe`` a file in our format was saved with (header only), or None."""
    _, meta = read_safetensors(path, prefix=NO_TENSORS)
    try:
        recipe = json.loads(meta.get(OUR_FORMAT_KEY, "{}")).get("recipe")
    except (json.JSONDecodeError, AttributeError):
        return None
    return recipe if isinstance(recipe, dict) else None


def ours_kind(path) -> str:
    """The model kind (``pairwise``, ``monocular``, ``mono3r``) of a file in our format, read
    from its header alone (no tensor is loaded)."""
    kind, _, _ = read_ours(path, prefix=NO_TENSORS)
    return kind


def read_ours(path, prefix: str | None = None) -> tuple[str, dict, dict[str, torch.Tensor]]:
    """``(kind, config, tensors)`` of our format; ``prefix`` as in :func:`read_safetensors`."""
    tensors, meta = read_safetensors(path, prefix)
    if OUR_FORMAT_KEY not in meta:
        raise CheckpointError(path, "safetensors file without mono3r metadata (not our format)")
    try:
        info = json.loads(meta[OUR_FORMAT_KEY])
        kind, config = info["kind"], info["config"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise CheckpointError(path, f"malformed mono3r metadata: {e}") from None
    base = info.get("base")
    if base is not None and prefix != NO_TENSORS:
        tensors = _with_base(path, base, prefix, tensors)
    return kind, config, tensors


def _with_base(path, base, prefix: str | None, tensors: dict) -> dict:
    """A file that stores only what differs from a shipped model: ``base = {"name", "prefix"}``
    names a shipped checkpoint (nothing else: a file never points at arbitrary paths) and the
    prefix of its tensors this file builds on; this file's own tensors take precedence."""
    base_file = _base_file(path, base)
    base_tensors, _ = read_safetensors(base_file, base["prefix"] + (prefix or ""))
    if prefix is None and "sha256" in base and _shared_digest(base_tensors, tensors) != base["sha256"]:
        raise CheckpointError(
            path,
            f"it builds on {base['name']} ({base_file}), whose shared tensors have changed since it was "
            "written; re-ship both together (python -m mono3r.train.ship)",
        )
    return {**base_tensors, **tensors}


def _shared_digest(base_tensors: dict, own: dict) -> str:
    """SHA-256 of the base tensors a file takes over (names and bytes, sorted by name)."""
    h = hashlib.sha256()
    for k in sorted(set(base_tensors) - set(own)):
        t = base_tensors[k].detach().cpu().contiguous()
        h.update(k.encode() + str(t.dtype).encode() + str(tuple(t.shape)).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _base_file(path, base) -> Path:
    """The shipped model ``base["name"]`` beside ``path`` (a folder of shipped files), else the
    package's. Anything but a shipped name and a string prefix is refused."""
    from .registry import SHIPPED, is_shipped_name, resolve_checkpoint

    if not isinstance(base, dict) or not is_shipped_name(base.get("name")) or not isinstance(base.get("prefix"), str):
        raise CheckpointError(path, "a 'base' must name a shipped model (mono3r-mini, ...) and a tensor prefix")
    sibling = Path(path).parent / SHIPPED[base["name"]]
    return sibling if sibling.is_file() else resolve_checkpoint(base["name"])
