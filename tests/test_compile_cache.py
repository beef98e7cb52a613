"""JAX's persistent compilation cache is safe to read back on this jaxlib.

The test suite shares one cache between its modules and subprocesses (``conftest.py``),
and ``MANIFOLD_CONTROL_JAX_CACHE`` offers it to users. An earlier jaxlib (0.10.0/0.10.1,
CPU) crashed the process while reading an entry back. This reproduces the conditions
under which that was seen: two processes at once on one fresh cache directory, each with
four threads compiling, writing, clearing the in-memory caches and reading the same
programs back (forward and reverse mode, loops of several lengths). A crash fails the
test with the child's exit status.
"""

import os
import subprocess
import sys
import textwrap

import pytest

STRESS = textwrap.dedent("""
    import os, sys, threading
    os.environ["MANIFOLD_CONTROL_JAX_CACHE"] = sys.argv[1]
    import jax, jax.numpy as jnp
    import manifold_control  # noqa: F401  (float64 and the cache directory)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

    def make(k):
        def f(x):
            def body(c, _):
                return jnp.sin(c) * (k + 1.0) + jnp.cos(c * k), None
            return jax.lax.scan(body, x, None, length=8 + k % 5)[0].sum()
        return f

    def work(tid):
        for _ in range(2):
            for k in range(12):
                jax.jit(make(k))(jnp.ones(3 + (k + tid) % 4)).block_until_ready()
                jax.jit(jax.grad(make(k)))(jnp.ones(5)).block_until_ready()
            jax.clear_caches()

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    print(len(os.listdir(sys.argv[1])))
""")


def test_cache_survives_threads_and_concurrent_processes(tmp_path):
    cache = str(tmp_path / "cache")
    script = tmp_path / "stress.py"
    script.write_text(STRESS)
    for _ in range(2):  # the second round starts on a full cache: reads only
        procs = [subprocess.Popen([sys.executable, str(script), cache], stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True) for _ in range(2)]
        results = [p.communicate(timeout=600) for p in procs]
        for p, (out, err) in zip(procs, results, strict=True):
            assert p.returncode == 0, f"exit status {p.returncode}: {err[-2000:]}"
            assert int(out.strip()) >= 24  # the entries are on disk: later reads hit them
    assert len(os.listdir(cache)) >= 24


def test_profile_counts_compilations_and_cache_hits():
    import jax
    import jax.numpy as jnp

    from manifold_control import profiling

    counter = profiling.counter()
    before = counter.snapshot()
    jax.jit(lambda x: jnp.sin(x) * 3.0 + 0.123456)(jnp.ones(7)).block_until_ready()
    spent = counter.snapshot() - before
    assert spent.compiles >= 1 and spent.compile_s > 0 and spent.trace_s > 0
    d = spent.as_dict(wall_s=spent.compile_s + spent.trace_s + 1.0)
    assert d["other_s"] == pytest.approx(1.0, abs=1e-3)
    text = profiling.table({"total": d})
    assert "compile s" in text.splitlines()[0] and text.splitlines()[1].startswith("total")
