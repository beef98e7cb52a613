"""Where a run's time goes: compilation against execution, per phase (``--profile``).

JAX reports every compilation through :mod:`jax.monitoring`: the time to trace a
function to a jaxpr, to lower it, and XLA's backend compile; a program read back from the
persistent compilation cache reports the compile time it saved instead. :class:`Counter`
listens to those events for the whole process; :meth:`Counter.snapshot` taken at the
start and the end of a phase gives the phase's :class:`Profile`: programs compiled, the
seconds spent compiling and tracing, cache hits, and what remains of the wall time
(execution and Python), and the **simulated seconds** of every trajectory the phase
integrated (:func:`record_simulated`: the experience a learner drew from the model, the
figure the RL baseline's budget is compared with). Phases that run at the same time in
threads (the two shaping branches) share the process's counters, so their compilations
(and simulated seconds) are attributed to whichever phases were open; the run's total is
exact.
"""

from __future__ import annotations

import threading
from dataclasses import asdict, dataclass
from typing import Any

import jax
import jax.monitoring
import numpy as np

_COMPILE = "/jax/core/compile/backend_compile_duration"
_TRACE = "/jax/core/compile/jaxpr_trace_duration"
_LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
_CACHE_HIT = "/jax/compilation_cache/compile_time_saved_sec"


@dataclass(frozen=True)
class Profile:
    """Compilation figures of a stretch of a run (differences of two snapshots)."""

    compiles: int = 0  #: programs compiled by XLA
    compile_s: float = 0.0  #: XLA's backend compile time, summed
    trace_s: float = 0.0  #: tracing and lowering, summed
    cache_hits: int = 0  #: programs read back from the persistent cache
    cache_saved_s: float = 0.0  #: compile time those hits saved
    #: simulated seconds of every trajectory integrated (summed over batch lanes)
    simulated_s: float = 0.0

    def __sub__(self, other: Profile) -> Profile:
        return Profile(*(a - b for a, b in zip(_values(self), _values(other), strict=True)))

    def __add__(self, other: Profile) -> Profile:
        return Profile(*(a + b for a, b in zip(_values(self), _values(other), strict=True)))

    def as_dict(self, wall_s: float | None = None) -> dict:
        """The figures, rounded, and with ``wall_s`` the rest (execution and Python)."""
        d = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in asdict(self).items()}
        if wall_s is not None:
            d["wall_s"] = round(wall_s, 3)
            d["other_s"] = round(max(wall_s - self.compile_s - self.trace_s, 0.0), 3)
        return d


def _values(p: Profile) -> tuple:
    return (p.compiles, p.compile_s, p.trace_s, p.cache_hits, p.cache_saved_s, p.simulated_s)


class Counter:
    """Process-wide totals of JAX's compilation events (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._totals = {_COMPILE: [0, 0.0], _TRACE: [0, 0.0], _LOWER: [0, 0.0],
                        _CACHE_HIT: [0, 0.0]}
        self._simulated = 0.0

    def listen(self, event: str, seconds: float, **_: object) -> None:
        """The :mod:`jax.monitoring` duration listener."""
        total = self._totals.get(event)
        if total is not None:
            with self._lock:
                total[0] += 1
                total[1] += seconds

    def add_simulated(self, seconds: float) -> None:
        """Count ``seconds`` of simulated time (see :func:`record_simulated`)."""
        with self._lock:
            self._simulated += seconds

    def snapshot(self) -> Profile:
        """The totals so far."""
        with self._lock:
            t = {k: tuple(v) for k, v in self._totals.items()}
            simulated = self._simulated
        return Profile(compiles=t[_COMPILE][0], compile_s=t[_COMPILE][1],
                       trace_s=t[_TRACE][1] + t[_LOWER][1], cache_hits=t[_CACHE_HIT][0],
                       cache_saved_s=t[_CACHE_HIT][1], simulated_s=simulated)


_counter: Counter | None = None
_counter_lock = threading.Lock()


def counter() -> Counter:
    """The process's :class:`Counter`, registered with JAX on first use."""
    global _counter
    with _counter_lock:
        if _counter is None:
            _counter = Counter()
            jax.monitoring.register_event_duration_secs_listener(_counter.listen)
        return _counter


def record_simulated(end_times: Any, lanes: int | None = None) -> None:
    """Count the simulated time of a finished rollout: ``end_times`` is its clock at the
    end, () or (B,) for a batch (every trajectory starts at 0); ``lanes``: of the first
    ``lanes`` only (the rest pad the batch to a shared program's shape: copies, not
    experience). A traced value (a rollout inside a transformation: its caller records
    the result) is ignored.

    Each trajectory counts once: the derivatives that forward or reverse mode carry
    along it (Jacobians of the stride map, gradients of eq. 6) are information the model
    gives for free and are not counted as extra experience.
    """
    if isinstance(end_times, jax.core.Tracer):
        return
    times = np.asarray(end_times, dtype=float)
    counter().add_simulated(float(np.sum(times if lanes is None else times[:lanes])))


def table(phases: dict[str, dict]) -> str:
    """A plain-text table of per-phase profiles (:meth:`Profile.as_dict` with wall)."""
    head = f"{'phase':<22}{'wall s':>9}{'compile s':>11}{'trace s':>9}{'programs':>10}" \
           f"{'cache hits':>12}{'other s':>9}{'simulated s':>13}"
    rows = [head]
    for name, d in phases.items():
        rows.append(f"{name:<22}{d['wall_s']:>9.1f}{d['compile_s']:>11.1f}{d['trace_s']:>9.1f}"
                    f"{d['compiles']:>10d}{d['cache_hits']:>12d}{d['other_s']:>9.1f}"
                    f"{d['simulated_s']:>13.1f}")
    return "\n".join(rows)
