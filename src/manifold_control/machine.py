"""What a result was computed on: the CPU, its instruction sets, and the numeric stack.

XLA compiles every program for the CPU it runs on. Two x86-64 machines with different
instruction sets (AVX2 against AVX-512, say) get differently vectorized code, whose sums
round differently in the last bits; the shaping loop of manifold control is chaotic
enough to grow such bits into different rings. A result therefore carries
:func:`describe` (written into every run's ``summary.json`` and every ``sweep.json``),
and caches of compiled programs are kept apart per :func:`fingerprint`.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from importlib import metadata

#: the CPU flags that change the code XLA generates (vector width, fused multiply-add)
ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512dq", "avx512bw",
             "avx512vl", "avx512_vnni", "avx512_bf16", "amx_tile")
PACKAGES = ("jax", "jaxlib", "numpy", "scipy")


def _cpuinfo() -> tuple[str, list[str]]:
    """The CPU's model name (with family/model/stepping, which a virtual machine's
    generic name hides) and flags from ``/proc/cpuinfo`` (Linux), else the platform's."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            text = fh.read()
    except OSError:
        return platform.processor() or platform.machine(), []
    first: dict[str, str] = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        first.setdefault(key.strip(), value.strip())
    model = first.get("model name") or platform.machine()
    ids = [first[k] for k in ("cpu family", "model", "stepping") if first.get(k)]
    if ids:
        model += f" (family/model/stepping {'/'.join(ids)})"
    return model, first.get("flags", "").split()


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def describe() -> dict:
    """The machine and numeric stack of this process, as JSON: CPU model, cores,
    instruction-set flags XLA uses, the versions of jax/jaxlib/numpy/scipy, Python, and
    ``XLA_FLAGS``."""
    model, flags = _cpuinfo()
    return {
        "cpu": model,
        "machine": platform.machine(),
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
        else os.cpu_count(),
        "isa": [f for f in ISA_FLAGS if f in flags],
        "python": platform.python_version(),
        "packages": {name: _version(name) for name in PACKAGES},
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def fingerprint() -> str:
    """A short hash of what decides XLA's generated code here: CPU model, instruction
    sets, jaxlib and ``XLA_FLAGS`` (not the core count)."""
    d = describe()
    key = {k: d[k] for k in ("cpu", "machine", "isa", "xla_flags")} | {
        "jaxlib": d["packages"]["jaxlib"]}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
