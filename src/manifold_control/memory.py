"""Returning freed memory to the operating system.

glibc's allocator keeps the memory a process has freed (JAX's compiled programs dropped
by ``jax.clear_caches``, the arrays of finished walks) in its heap for reuse, so the
resident size of a long process only grows: a test suite that clears its compiled
programs after each module still peaked at 4.4 GB resident. :func:`trim_heap` gives the
free pages back (``malloc_trim``); measured on three test modules, the resident size
after each fell from about 1.4 GB to 0.4 GB.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import gc


@functools.cache
def _malloc_trim():
    """glibc's ``malloc_trim``, or ``None`` where the C library has none (macOS, musl)."""
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):
        return None


def trim_heap() -> bool:
    """Collect garbage and return the heap's free pages to the operating system; whether
    the C library could (glibc only: elsewhere this only collects garbage)."""
    gc.collect()
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
