"""JAX configuration shared by the whole package: float64 everywhere, opt-in compile cache.

Importing :mod:`manifold_control` switches JAX to 64-bit floats before any array is
made; nothing in this package is float32. Compilations can be kept on disk (JAX's
persistent cache) by setting ``MANIFOLD_CONTROL_JAX_CACHE`` to a directory. The cache
is off by default: on jaxlib 0.10 (CPU) reading an entry back has crashed the process
(a segmentation fault inside ``compilation_cache.get_executable_and_time``, seen in CI),
and a warm cache only saves ~30 s of the compass experiment.
"""

from __future__ import annotations

import os

import jax

jax.config.update("jax_enable_x64", True)

_cache_dir = os.environ.get("MANIFOLD_CONTROL_JAX_CACHE", "")
if _cache_dir:
    jax.config.update("jax_compilation_cache_dir", _cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
