"""JAX configuration shared by the whole package: float64 everywhere, opt-in compile cache.

Importing :mod:`manifold_control` switches JAX to 64-bit floats before any array is
made; nothing in this package is float32. Compilations can be kept on disk (JAX's
persistent cache) by setting ``MANIFOLD_CONTROL_JAX_CACHE`` to a directory, or by
:func:`use_compile_cache` (what a sweep does for its seeds). A cached program is the
same machine code as a fresh compilation, so results do not change. The cache is off by
default for single commands: jaxlib 0.10.0/0.10.1 (CPU) could crash reading an entry
back (a segmentation fault inside ``compilation_cache.get_executable_and_time``);
``tests/test_compile_cache.py`` stresses it on every test run and passes on 0.10.2.
"""

from __future__ import annotations

import os

import jax

jax.config.update("jax_enable_x64", True)


def use_compile_cache(path: str, min_compile_s: float = 0.5) -> None:
    """Keep every compilation of at least ``min_compile_s`` seconds in ``path`` (JAX's
    persistent compilation cache), for this process from now on."""
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_s)


_cache_dir = os.environ.get("MANIFOLD_CONTROL_JAX_CACHE", "")
if _cache_dir:
    use_compile_cache(_cache_dir)
