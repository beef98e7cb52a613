"""A sweep: one experiment over many seeds, each a full run, and its statistics.

``manifold-control sweep EXPERIMENT --seeds 0-15 --out DIR`` runs ``reproduce
EXPERIMENT --seed S`` for every seed into ``DIR/seed_SSS/`` (every output of a run, and
resumable as a run is), then aggregates the runs' headline figures
(:func:`figures_of_merit`) into ``DIR/sweep.json``: per-seed values, median,
inter-quartile range, min, max, mean, and seeded bootstrap 95% intervals of the median
and of the mean; ``DIR/sweep.png``, one panel per figure of merit; and
``DIR/report.html``.

* **Resuming.** A seed whose ``summary.json`` exists is finished and not run again; an
  unfinished one resumes from its finished pieces. ``sweep.json`` is computed from the
  seeds' summaries only, so a killed and rerun sweep writes the same one (apart from
  its wall times).
* **Backends** (:mod:`manifold_control.experiments.backends`) run :func:`run_seed`, the
  same function everywhere: local spawned processes, or Ray tasks. A seed's summary does
  not depend on the backend, the number of processes or threads.
* **Compiled programs** are shared between the seeds through JAX's persistent cache in
  ``DIR/.compile_cache/<machine fingerprint>/`` (or ``MANIFOLD_CONTROL_JAX_CACHE`` when
  set): a cached program is the same machine code, so the results do not change.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from manifold_control import machine
from manifold_control import terrain as terrain_mod
from manifold_control.errors import InputError
from manifold_control.experiments import config as config_mod
from manifold_control.experiments import registry

SCHEMA = 1
SWEEP_JSON = "sweep.json"
FIGURE = "sweep.png"
CACHE = ".compile_cache"
MAX_SEEDS = 10_000
#: bootstrap resamples of each interval
RESAMPLES = 10_000
_SEED_DIR = re.compile(r"seed_(\d+)$")

#: the figures of merit a sweep aggregates (those a run's summary has), in this order
MERITS: dict[str, str] = {
    "composite_success": "composite's success on the trial terrains (compass: round trips)",
    "composite_descent_success": "composite's success on the descents (compass)",
    "best_ring_success": "best single ring's success on the trial terrains",
    "best_ring_descent_success": "best single ring's success on the descents",
    "baseline_success": "the built-in controller's success (passive, HZD)",
    "coverage_low": "lower end of the rings' margins together (rad)",
    "coverage_high": "upper end of the rings' margins together (rad)",
    "composite_mfpt": "composite's mean first passage time (steps)",
    "shaped_rings": "rings the shaping made (iterations completed)",
    "wall_s": "wall time of the run (s), over all its parts",
}


def parse_seeds(text: str) -> list[int]:
    """Seeds from ``A-B`` (inclusive), ``S``, or a comma list of both (``0-3,8``)."""
    seeds: list[int] = []
    for part in text.split(","):
        m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if m is None:
            raise InputError(f"--seeds {text!r}: expected A-B, S or a comma list of them "
                             "(non-negative integers)")
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) is not None else lo
        if hi < lo:
            raise InputError(f"--seeds {part.strip()}: the range ends below its start")
        if hi - lo + 1 + len(seeds) > MAX_SEEDS:
            raise InputError(f"--seeds {text!r}: more than {MAX_SEEDS} seeds")
        seeds.extend(range(lo, hi + 1))
    if len(set(seeds)) != len(seeds):
        raise InputError(f"--seeds {text!r}: a seed is named twice")
    return seeds


def seed_dir(out: str, seed: int) -> str:
    return os.path.join(out, f"seed_{seed:03d}")


@dataclass(frozen=True)
class SeedTask:
    """One seed of a sweep: everything :func:`run_seed` needs (picklable)."""

    experiment: str
    seed: int
    quick: bool
    options: tuple  #: sorted ``(name, value)`` pairs of experiment options
    out: str  #: the sweep directory (absolute)
    threads: int | None = None  #: threads of the run (``RunDir`` workers)
    cache: str | None = None  #: base of the persistent compile cache, or ``None``

    def config(self) -> Any:
        return registry.build_config(self.experiment, quick=self.quick, seed=self.seed,
                                     options=dict(self.options))


def run_seed(task: SeedTask) -> int:
    """Run (or resume) one seed's whole experiment into ``seed_SSS/``; returns the seed.
    Every backend runs this function."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    from manifold_control import _jax

    if task.cache and not os.environ.get("MANIFOLD_CONTROL_JAX_CACHE"):
        _jax.use_compile_cache(os.path.join(task.cache, machine.fingerprint()), 0.1)
    spec = registry.experiment(task.experiment)
    spec.EXPERIMENT.start(seed_dir(task.out, task.seed), task.config(), progress=False,
                          workers=task.threads)
    return task.seed


def _read(path: str) -> Any:
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot be read ({exc}); delete it to recompute") from None


def check_out(out: str, experiment: str, tasks: Sequence[SeedTask]) -> None:
    """Refuse an ``out`` that holds a run (not a sweep), another experiment's sweep, or
    seeds run with another configuration; reads only."""
    if not os.path.isdir(out):
        return
    if os.path.exists(os.path.join(out, "config.json")):
        raise InputError(f"--out {out}: holds a run of reproduce, not a sweep; use another "
                         "--out")
    path = os.path.join(out, SWEEP_JSON)
    if os.path.exists(path):
        other = _read(path).get("experiment")
        if other != experiment:
            raise InputError(f"--out {out}: holds a sweep of {other}, not {experiment}")
    first = tasks[0]
    for name in sorted(os.listdir(out)):
        m = _SEED_DIR.match(name)
        config_path = os.path.join(out, name, "config.json")
        if m is None or not os.path.exists(config_path):
            continue
        seed = int(m.group(1))
        theirs = _read(config_path)
        ours = config_mod.to_dict(SeedTask(experiment, seed, first.quick, first.options,
                                           out).config())
        if set(theirs) != set(ours):
            raise InputError(f"--out {out}: {name} holds a run of another experiment, not "
                             f"{experiment}; use another --out")
        if theirs != ours:
            raise InputError(f"--out {out}: {name} holds a run with another configuration "
                             "(--quick or an experiment option differs); use another --out "
                             "or the same options")


def finished(task: SeedTask) -> bool:
    return os.path.exists(os.path.join(seed_dir(task.out, task.seed), "summary.json"))


# --- aggregation -------------------------------------------------------------------------
def _number(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else None


def _mfpt(value: Any) -> float | None:
    """The composite's MFPT from ``summary["mfpt"]``: a number, ``{"mfpt": x}`` or
    ``{"composite": {"mfpt": x}}``."""
    if isinstance(value, dict):
        value = value.get("composite", value)
        value = value.get("mfpt") if isinstance(value, dict) else value
    return _number(value)


def figures_of_merit(summary: dict) -> dict[str, float]:
    """The headline figures (:data:`MERITS`) of one run's ``summary.json`` that it has."""
    out: dict[str, float | None] = {}
    coverage = summary.get("coverage")
    if isinstance(coverage, list) and len(coverage) == 2:
        out["coverage_low"], out["coverage_high"] = map(_number, coverage)
    for key, kind in (("rough_terrain_stats", ""), ("rough_terrain_descent_stats", "descent_")):
        stats = summary.get(key)
        if not isinstance(stats, dict):
            continue
        rates = {name: _number(s.get("success_rate")) for name, s in stats.items()
                 if isinstance(s, dict)}
        out[f"composite_{kind}success"] = rates.pop("composite", None)
        builtin = [name for name in rates if name in registry.BUILTINS]
        if builtin:
            out[f"baseline_{kind}success"] = rates.pop(builtin[0])
        rings = [r for r in rates.values() if r is not None]
        if rings:
            out[f"best_ring_{kind}success"] = max(rings)
    out["composite_mfpt"] = _mfpt(summary.get("mfpt"))
    rings = summary.get("rings", summary.get("iterations"))
    if isinstance(rings, list):
        out["shaped_rings"] = float(max(0, len(rings) - 1))
    out["wall_s"] = _number((summary.get("wall_s") or {}).get("total"))
    return {k: out[k] for k in MERITS if out.get(k) is not None}


def statistics(values: Sequence[float], rng: np.random.Generator,
               resamples: int = RESAMPLES) -> dict:
    """Median, inter-quartile range, min, max, mean of ``values``, and percentile
    bootstrap 95% intervals of the median and the mean (``resamples`` draws of ``rng``)."""
    x = np.asarray(values, dtype=float)
    q25, median, q75 = np.percentile(x, [25, 50, 75])
    boot = x[rng.integers(0, len(x), size=(resamples, len(x)))]
    med_ci = np.percentile(np.median(boot, axis=1), [2.5, 97.5])
    mean_ci = np.percentile(boot.mean(axis=1), [2.5, 97.5])
    return {"n": len(x), "median": float(median), "iqr": [float(q25), float(q75)],
            "min": float(x.min()), "max": float(x.max()), "mean": float(x.mean()),
            "median_ci95": [float(v) for v in med_ci],
            "mean_ci95": [float(v) for v in mean_ci]}


def aggregate(out: str, experiment: str, tasks: Sequence[SeedTask], *,
              bootstrap_seed: int = 0, resamples: int = RESAMPLES,
              elapsed_s: float | None = None) -> dict:
    """``sweep.json`` (and ``sweep.png``) from the finished seeds' summaries."""
    per_seed, platforms = [], []
    for task in tasks:
        summary = _read(os.path.join(seed_dir(out, task.seed), "summary.json"))
        per_seed.append({"seed": task.seed, "dir": os.path.basename(seed_dir(out, task.seed)),
                         **figures_of_merit(summary)})
        if summary.get("platform") not in platforms:
            platforms.append(summary.get("platform"))
    stats = {}
    for name in MERITS:
        values = [row[name] for row in per_seed if name in row]
        if values:
            rng = np.random.default_rng([bootstrap_seed, zlib.crc32(name.encode())])
            stats[name] = statistics(values, rng, resamples) | {"description": MERITS[name]}
    data = {"schema": SCHEMA, "experiment": experiment, "quick": tasks[0].quick,
            "options": dict(tasks[0].options), "seeds": [t.seed for t in tasks],
            "per_seed": per_seed, "statistics": stats,
            "bootstrap": {"resamples": resamples, "seed": bootstrap_seed,
                          "interval": "percentile, 95%"},
            "platforms": platforms, "figures": [FIGURE],
            "wall_s": {"seeds_total": float(sum(r.get("wall_s", 0.0) for r in per_seed)),
                       "this_sweep": elapsed_s}}
    from manifold_control.viz import report
    from manifold_control.viz import sweep as sweep_fig

    sweep_fig.plot_sweep(data, os.path.join(out, FIGURE))
    terrain_mod.write_json_atomic(os.path.join(out, SWEEP_JSON), data)
    report.write_report(out)
    return data


def run(experiment: str, seeds: Sequence[int], out: str, *, quick: bool = False,
        options: dict | None = None, backend: str = "local", address: str | None = None,
        processes: int | None = None, threads: int | None = None, progress: bool = True,
        bootstrap_seed: int = 0, compile_cache: bool = True) -> dict:
    """Run (or resume) the sweep of ``experiment`` over ``seeds`` into ``out``; returns
    the ``sweep.json`` data. Bad input (another experiment's ``out``, an unreachable Ray
    ``address``) raises :class:`InputError` before anything is written."""
    from manifold_control.experiments import backends

    t0 = time.perf_counter()
    registry.experiment(experiment)
    out = os.path.abspath(out)
    opts = tuple(sorted((k, v) for k, v in (options or {}).items() if v))
    cache = os.path.join(out, CACHE) if compile_cache else None
    tasks = [SeedTask(experiment, s, quick, opts, out, threads, cache) for s in seeds]
    tasks[0].config()  # the options apply to this experiment
    backends.validate(backend, address)
    check_out(out, experiment, tasks)
    todo = [t for t in tasks if not finished(t)]
    if todo:  # a backend (a Ray instance) only when there is something to run
        with backends.open_backend(backend, address=address, processes=processes,
                                   tasks=len(todo)) as pool:
            os.makedirs(out, exist_ok=True)
            todo = [dataclasses.replace(t, threads=threads or pool.threads) for t in todo]
            pool.run(run_seed, todo, progress=progress, done=len(tasks) - len(todo),
                     total=len(tasks))
    return aggregate(out, experiment, tasks, bootstrap_seed=bootstrap_seed,
                     elapsed_s=time.perf_counter() - t0)
