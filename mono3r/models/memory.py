"""Freeing a module's weights in place, for pipelines that need a branch only for one phase."""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import gc

import torch
from torch import nn


def release_weights_(module: nn.Module) -> nn.Module:
    """Replace every parameter and buffer of ``module`` by a weightless ``meta`` tensor of the
    same shape and dtype, so its memory is returned once nothing else refers to it. The
    module keeps its structure (and state-dict keys) but cannot run afterwards."""
    for sub in module.modules():
        for name, p in sub._parameters.items():
            if p is not None:
                sub._parameters[name] = nn.Parameter(_meta_like(p), requires_grad=p.requires_grad)
        for name, b in sub._buffers.items():
            if b is not None:
                sub._buffers[name] = _meta_like(b)
    return module


def is_released(module: nn.Module) -> bool:
    """True if any weight of ``module`` was released (or was never loaded)."""
    return any(t.is_meta for t in (*module.parameters(), *module.buffers()))


def _meta_like(t: torch.Tensor) -> torch.Tensor:
    # shape/dtype only: packed (oneDNN) tensors have no strides to copy
    return torch.empty(t.shape, dtype=t.dtype, device="meta")


def return_memory_to_os() -> None:
    """Collect garbage and, with glibc, trim the heap: freed weights smaller than glibc's mmap
    threshold (packed GEMM weights among them) otherwise stay in the process's resident set."""
    gc.collect()
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)


@contextlib.contextmanager
def weights_in_own_pages(threshold: int = 1 << 20, after: int = 32 << 20):
    """While active, every allocation of ``threshold`` bytes or more gets pages of its own
    (glibc's mmap threshold), so weights loaded inside are returned to the OS as soon as they
    are released, and a packed GEMM buffer is resident only where MKL writes it (MKL sizes
    its fp32 buffers 1.7-3.3x the weight and fills about 1x; placed in recycled heap memory
    the whole buffer would count). On exit the threshold is ``after`` (glibc's own ceiling
    for its adaptive threshold on 64-bit), so activations keep using the heap. No-op
    without glibc."""
    libc = _libc()
    if libc is None or not hasattr(libc, "mallopt"):
        yield
        return
    libc.mallopt(_M_MMAP_THRESHOLD, threshold)
    try:
        yield
    finally:
        libc.mallopt(_M_MMAP_THRESHOLD, after)


_M_MMAP_THRESHOLD = -3  # glibc mallopt parameter


@functools.cache
def _libc():
    # find_library runs ldconfig: look it up once per process
    name = ctypes.util.find_library("c")
    try:
        lib = ctypes.CDLL(name) if name else None
    except OSError:
        return None
    return lib if lib is not None and hasattr(lib, "malloc_trim") else None
