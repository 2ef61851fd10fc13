"""Memory for inference pipelines: freeing a module's weights in place (for a branch needed in
one phase only), and glibc allocator settings for loading weights and for large activations."""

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
def weights_in_own_pages(threshold: int = 1 << 20):
    """While active, every allocation of ``threshold`` bytes or more gets pages of its own
    (glibc's mmap threshold), so weights loaded inside are returned to the OS as soon as they
    are released, and a packed GEMM buffer is resident only where MKL writes it (MKL sizes
    its fp32 buffers 1.7-3.3x the weight and fills about 1x; placed in recycled heap memory
    the whole buffer would count). On exit the threshold is what it was before (32 MiB,
    glibc's ceiling for its adaptive threshold on 64-bit, or :func:`activations_in_heap`'s).
    The heap is trimmed first (glibc serves even a large request from free heap memory at the
    top before it maps new pages), and is trimmed as usual while loading, so temporaries of the
    load and of weight packing do not stay resident. No-op without glibc."""
    return_memory_to_os()
    with _mallopt({_M_MMAP_THRESHOLD: threshold, _M_TRIM_THRESHOLD: _GLIBC_TRIM_THRESHOLD}):
        yield


@contextlib.contextmanager
def activations_in_heap(mmap_threshold: int = 1 << 30, keep: int = 1 << 30):
    """While active, large activations come from the heap and freed ones stay there for the
    next layer, instead of each getting fresh pages from the OS: glibc maps every block above
    32 MiB (a DPT feature map of two 224x224 views in fp32 is 51 MB) on its own and unmaps it
    when freed, so each such tensor costs a page fault per 4 KiB on first write, 4-6x the
    time of a ReLU over it (measured). Up to ``keep`` bytes of freed heap stay mapped while
    active; the heap is trimmed on exit. Weights loaded inside a nested
    :func:`weights_in_own_pages` still get pages of their own. No-op without glibc."""
    try:
        with _mallopt({_M_MMAP_THRESHOLD: mmap_threshold, _M_TRIM_THRESHOLD: keep}):
            yield
    finally:
        return_memory_to_os()  # with the usual thresholds back


# glibc's mallopt parameters, and the values in force when mono3r has not changed them: for
# the threshold the ceiling of glibc's adaptive value, for the others glibc's defaults.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_GLIBC_TRIM_THRESHOLD = 128 << 10
_in_force = {_M_MMAP_THRESHOLD: 32 << 20, _M_TRIM_THRESHOLD: _GLIBC_TRIM_THRESHOLD}


@contextlib.contextmanager
def _mallopt(values: dict[int, int]):
    """Set glibc malloc parameters for the duration; nested uses restore the outer values."""
    libc = _libc()
    if libc is None or not hasattr(libc, "mallopt"):
        yield
        return
    before = {k: _in_force[k] for k in values}
    for k, v in values.items():
        libc.mallopt(k, v)
        _in_force[k] = v
    try:
        yield
    finally:
        for k, v in before.items():
            libc.mallopt(k, v)
            _in_force[k] = v


@functools.cache
def _libc():
    # find_library runs ldconfig: look it up once per process
    name = ctypes.util.find_library("c")
    try:
        lib = ctypes.CDLL(name) if name else None
    except OSError:
        return None
    return lib if lib is not None and hasattr(lib, "malloc_trim") else None
