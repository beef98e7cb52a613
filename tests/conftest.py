"""Test configuration: float64 (imported through the package), a compilation cache for
the whole run, and shared fixtures."""

import atexit
import os
import shutil
import tempfile

# One persistent compilation cache per test run, fresh and private to it, shared by this
# process and the command-line subprocesses it starts (they inherit the variable): a
# program compiled by one module or subprocess is read back by the others, also after
# the per-module cache clearing below. Set before the package is imported; an existing
# setting is kept (``tests/test_compile_cache.py`` checks the cache is safe to read back
# under threads and concurrent processes).
if not os.environ.get("MANIFOLD_CONTROL_JAX_CACHE"):
    _CACHE = tempfile.mkdtemp(prefix="manifold-control-test-jax-cache-")
    os.environ["MANIFOLD_CONTROL_JAX_CACHE"] = _CACHE
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)

import jax  # noqa: E402
import pytest  # noqa: E402

import manifold_control  # noqa: E402, F401  (switches JAX to float64)
from manifold_control import memory  # noqa: E402

assert jax.config.jax_enable_x64
# in this process, also the small programs (eager operations, ~0.05 s each) that every
# module compiles again after the clearing below
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.05)


@pytest.fixture(scope="session")
def compass():
    from manifold_control.walkers.compass_gait import CompassGait

    return CompassGait()


@pytest.fixture(scope="session")
def quick_compass_run(tmp_path_factory):
    """One quick compass experiment for the whole session: ``(run directory, summary)``.

    Tests that share it only read the directory (or add files beside the run's own)."""
    from manifold_control.experiments import compass

    out = str(tmp_path_factory.mktemp("quick-compass") / "compass")
    summary = compass.run(out, compass.CompassConfig.quick(), progress=False)
    return out, summary


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module.

    A whole-suite process otherwise keeps every executable it ever compiled (7+ GB and
    tens of thousands of memory mappings by the end of the suite; the process crashed
    inside XLA's compiler late in the suite, near the kernel's default
    ``vm.max_map_count`` of 65530), and give the freed heap back to the operating system
    (without it the resident size only grows, to 4.4 GB by the end of the suite).
    """
    yield
    jax.clear_caches()
    memory.trim_heap()
