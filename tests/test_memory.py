"""glibc allocator settings for inference: large activations reuse heap pages, weights get their own.

Each check runs in a fresh interpreter: what glibc does with a request depends on the free
blocks earlier tests left in the heap.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from mono3r.models import memory

GLIBC = pytest.mark.skipif(sys.platform != "linux" or memory._libc() is None, reason="glibc allocator settings only")

HELPERS = """
import resource, torch
from mono3r.models import memory
MIB = 1 << 20

def faults_of_reuse(nbytes):
    # fewest minor page faults over four rounds of writing a fresh tensor and freeing it: the
    # steady state (a first free block can be a little short for the next aligned request)
    faults = []
    for _ in range(4):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        torch.ones(nbytes // 4)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    return min(faults)

def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096
"""


def _run(body: str) -> None:
    code = HELPERS + textwrap.dedent(body)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]


@GLIBC
def test_large_activations_reuse_pages_only_inside():
    _run(
        """
        pages = 48 * MIB // 4096  # 48 MiB: above glibc's 32 MiB mmap ceiling
        outside = faults_of_reuse(48 * MIB)
        assert outside > pages // 2, outside  # fresh pages from the OS each time
        with memory.activations_in_heap():
            inside = faults_of_reuse(48 * MIB)
            assert inside < pages // 20, inside
            with memory.weights_in_own_pages():
                pass
            again = faults_of_reuse(48 * MIB)
            assert again < pages // 20, f"weights_in_own_pages must restore the setting: {again}"
        # (afterwards the heap's free blocks still serve large requests: glibc looks in its bins
        # before it maps; exiting trimmed them, so they are not resident until used)
        assert memory._in_force[memory._M_MMAP_THRESHOLD] == 32 * MIB
        """
    )


@GLIBC
def test_released_weights_leave_the_resident_set():
    _run(
        """
        with memory.weights_in_own_pages():
            weights = [torch.ones(MIB) for _ in range(32)]  # 32 weights of 4 MiB, written
        loaded = rss()
        del weights
        memory.return_memory_to_os()
        freed = loaded - rss()
        assert freed > 0.9 * 128 * MIB, freed
        """
    )
