"""memory.trim_heap gives freed heap pages back to the operating system (glibc)."""

import ctypes
import ctypes.util

import pytest

from manifold_control import memory


def _rss_mb() -> float:
    with open("/proc/self/status", encoding="ascii") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith("VmRSS")) / 1024


@pytest.mark.skipif(memory._malloc_trim() is None, reason="needs glibc's malloc_trim")
def test_freed_heap_between_live_blocks_goes_back_to_the_system():
    """190 MB of 16 KB blocks freed between small blocks still in use stay resident (no
    free block can merge into the heap's top) until trim_heap returns their pages."""
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    blocks, pins = [], []
    for _ in range(12_000):
        blocks.append(libc.malloc(16384))
        ctypes.memset(blocks[-1], 1, 16384)  # touched: resident
        pins.append(libc.malloc(64))
    for b in blocks:
        libc.free(b)
    before = _rss_mb()
    assert memory.trim_heap() is True
    after = _rss_mb()
    for p in pins:
        libc.free(p)
    assert before - after > 100, (before, after)
