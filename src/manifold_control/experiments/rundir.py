"""The run directory of an experiment: configuration, rings, measurements, log, timings.

Shared by the paper's experiments (``reproduce compass``, ``reproduce rabbit``). Every
finished piece (a ring, a measurement, the trials) is written atomically the moment it
is done, and asked for first on the next run, so an interrupted run resumes where it
stopped; a directory holding a run of another configuration is refused.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
from tqdm import tqdm

from manifold_control import simulate
from manifold_control import terrain as terrain_mod
from manifold_control.analysis import limit_cycle, margins
from manifold_control.control import files
from manifold_control.control import ring as ring_mod
from manifold_control.errors import InputError
from manifold_control.experiments import config as config_mod


class RunDir:
    """One run directory: paths, the log, progress bars, phase timings, cached pieces.

    Args:
        out: the directory (created with ``rings/`` and ``measurements/``).
        config: the run's configuration (a frozen dataclass), written to
            ``config.json``; a directory holding another configuration is refused.
        walker_name: the walker of every controller file of the run.
        progress: show tqdm progress bars.
        workers: threads of :meth:`map` (``None``: one per CPU core). The results do not
            depend on it.
    """

    def __init__(self, out: str, config: Any, walker_name: str, progress: bool = True,
                 workers: int | None = None):
        self.out, self.config, self.walker_name, self.progress = out, config, walker_name, progress
        self.workers = max(1, workers if workers is not None else len(os.sched_getaffinity(0)))
        self.phase_s: dict[str, float] = {}
        os.makedirs(os.path.join(out, "rings"), exist_ok=True)
        os.makedirs(os.path.join(out, "measurements"), exist_ok=True)
        self._check_config()

    def path(self, *parts: str) -> str:
        return os.path.join(self.out, *parts)

    def log(self, message: str) -> None:
        """Append a time-stamped line to ``log.txt``."""
        with open(self.path("log.txt"), "a", encoding="utf-8") as fh:
            fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {message}\n")

    def bar(self, total: int, desc: str):
        return tqdm(total=total, desc=desc, disable=not self.progress, leave=False)

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any], bar=None) -> list:
        """``[fn(item) for item in items]``, in up to ``workers`` threads.

        A compiled JAX program releases the GIL while it runs, and XLA runs one walk batch
        on one core, so independent pieces (the margins of different rings, their trials,
        the two shaping branches) in threads use every core. Results keep the order of
        ``items``; ``bar`` (if given) advances as each finishes; the first exception is
        raised once the running pieces are done (what they finished is on disk).
        """
        with ThreadPoolExecutor(max(1, min(self.workers, len(items)))) as pool:
            futures = [pool.submit(fn, item) for item in items]
            if bar is not None:
                for f in futures:
                    f.add_done_callback(lambda _: bar.update(1))
            try:
                return [f.result() for f in futures]
            except BaseException:
                pool.shutdown(cancel_futures=True)
                raise

    def timed(self, phase: str):
        """Context manager adding the wall time of its block to ``phase_s[phase]``."""
        run = self

        class _Timer:
            def __enter__(self):
                self.t = time.perf_counter()

            def __exit__(self, *exc):
                run.phase_s[phase] = run.phase_s.get(phase, 0.0) + time.perf_counter() - self.t

        return _Timer()

    def _check_config(self) -> None:
        path = self.path("config.json")
        data = config_mod.to_dict(self.config)
        if os.path.exists(path):
            if config_mod.load_json(path) != data:
                raise InputError(f"{self.out} holds a run with a different configuration; "
                                 "use another --out or the same options")
            return
        terrain_mod.write_json_atomic(path, data)

    def cached_json(self, relpath: str, compute: Callable[[], dict]) -> dict:
        """The JSON at ``relpath`` if a previous run wrote it, else ``compute()`` written
        atomically there."""
        path = self.path(relpath)
        if os.path.exists(path):
            return config_mod.load_json(path)
        data = compute()
        terrain_mod.write_json_atomic(path, data)
        return data

    # --- rings ----------------------------------------------------------------------------
    def save_ring(self, name: str, ring: ring_mod.Ring, **meta: Any) -> None:
        """Write ``rings/NAME.npz`` (schema-versioned controller file, metadata ``meta``)."""
        files.save_controller(
            self.path("rings", f"{name}.npz"), ring.params, walker=self.walker_name,
            kind="ring",
            rings=[{"ring_id": 0, "incline": ring.incline, "iteration": ring.iteration,
                    "name": name, **meta}],
            info=ring.info())
        self.log(f"ring {name}: incline {ring.incline:+.4f} " + json.dumps(ring.report))

    def stop_record(self, branch: str) -> tuple[Callable[[], str | None],
                                                Callable[[str], None]]:
        """``(load_stop, save_stop)`` for :func:`shaping.shape`: why the shaping branch
        ``branch`` stopped, kept in ``rings/BRANCH_stopped.json``."""
        path = self.path("rings", f"{branch}_stopped.json")

        def load() -> str | None:
            return config_mod.load_json(path)["stopped"] if os.path.exists(path) else None

        def save(why: str) -> None:
            terrain_mod.write_json_atomic(path, {"stopped": why})

        return load, save

    def load_ring(self, name: str) -> ring_mod.Ring | None:
        """The ring ``rings/NAME.npz`` of a previous run, or ``None``."""
        path = self.path("rings", f"{name}.npz")
        if not os.path.exists(path):
            return None
        stored = files.load_controller(path, walker=self.walker_name)
        info = stored.metadata["info"]
        report = {k: v for k, v in info.items()
                  if k not in ("incline", "iteration", "start_state")}
        return ring_mod.Ring(stored.params, float(info["incline"]), int(info["iteration"]),
                             np.asarray(info["start_state"]), None, report)


def measure(walker, policy: simulate.Policy, params: Any, x0: Any, *, incline: float,
            span: tuple[float, float], step: float, dt: float, refine_rounds: int = 2,
            refine_points: int = 7, floquet: bool = True) -> dict:
    """The paper's 10 s stability margins around ``incline`` and the controller's gait on
    ``incline``: Floquet multipliers, period, step length and the criterion
    ``cost = (1/step length) int u.u dt`` over one stride from the fixed point (the HZD
    papers' J; JSON-able). ``floquet=False`` measures the margins only."""
    opts = simulate.SimOptions(dt=dt)
    m = margins.margins(walker, policy, params, x0, center=incline, span=span, step=step,
                        refine_rounds=refine_rounds, refine_points=refine_points, options=opts)
    if not floquet:
        return {"incline": incline, "margins": m.to_json()}
    try:
        cyc = limit_cycle.fixed_point(walker, policy, params, x0,
                                      ground=terrain_mod.slope(incline), options=opts)
        # one stride from the fixed point; the time bound is the same for every
        # controller (it is static: a bound of a few periods compiled a new program for
        # each ring) and the loop stops at the heel strike
        one = simulate.rollout(walker, policy, params, cyc.fixed_point,
                               ground=terrain_mod.slope(incline),
                               seconds=2.0 * opts.max_step_time,
                               options=simulate.SimOptions(dt=dt, stop_after=1, max_impacts=1,
                                                           early_exit=True))
        floquet = {"multipliers": [float(abs(v)) for v in cyc.multipliers],
                   "stable": cyc.stable, "period": cyc.period, "step_length": cyc.step_length,
                   "speed": cyc.speed, "cost": float(one.effort) / cyc.step_length,
                   "fixed_point": [float(v) for v in cyc.fixed_point]}
    except limit_cycle.NoLimitCycle as exc:
        floquet = {"multipliers": None, "stable": False, "note": str(exc)}
    return {"incline": incline, "margins": m.to_json(), **floquet}
