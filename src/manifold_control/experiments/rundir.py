"""The run directory of an experiment: configuration, rings, measurements, log, timings.

Shared by the paper's experiments (``reproduce compass``, ``reproduce rabbit``). Every
finished piece (a ring, a measurement, the trials) is written atomically the moment it
is done, and asked for first on the next run, so an interrupted run resumes where it
stopped; a directory holding a run of another configuration is refused.

Reliability (``docs/reliability.md``):

* **Lock.** ``DIR/.lock`` (pid, host, start time; created with ``O_EXCL``) is held from
  the moment a :class:`RunDir` opens until it is closed or dropped (or the process is
  interrupted): a second run on the same directory is refused with one line. A lock
  whose process no longer runs on this host is stale and taken over, with a warning in
  ``log.txt`` and on stderr.
* **Damaged pieces.** Every piece a run would read back (``config.json``, ``timings.json``,
  ``rings/*.npz``, ``rings/*_stopped.json``, ``measurements/**/*.json``, ``trials.json``,
  ``rough_terrain.json``) is checked when the directory opens, before any work. One
  that cannot be read or lacks what the run needs is reported in one line naming the
  file and what to do (delete it: the run then recomputes it); nothing is recomputed
  behind the user's back.
* **Temporary files** of writes cut short by an interrupt are removed when the
  directory opens.
* **Timings.** ``timings.json`` records the wall time of every part of a run (each
  resume is a part); :meth:`RunDir.wall_s` sums them per phase.
"""

from __future__ import annotations

import fnmatch
import gc
import json
import math
import os
import socket
import sys
import time
import weakref
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
from tqdm import tqdm

from manifold_control import interrupts, memory, profiling, simulate
from manifold_control import terrain as terrain_mod
from manifold_control.analysis import limit_cycle, margins
from manifold_control.control import files
from manifold_control.control import ring as ring_mod
from manifold_control.errors import InputError
from manifold_control.experiments import config as config_mod

LOCK = ".lock"
TIMINGS = "timings.json"
#: compilation against the rest of the wall time, per phase of this part of the run
PROFILE = "profile.json"
#: name patterns of the temporary files of atomic writes (terrain.write_json_atomic,
#: files.save_controller, the figures and GIFs)
TEMPORARY = (".tmp-*", ".*.tmp")
#: what a JSON piece must hold, by path pattern (relative to the run directory): the
#: keys the experiments read back (a nested tuple: keys of an object under that key)
JSON_PIECES: dict[str, dict[str, tuple[str, ...]]] = {
    "config.json": {},
    TIMINGS: {"parts": ()},
    "trials.json": {"showcase": ("outcome",), "stats": ()},
    "rings/*_stopped.json": {"stopped": ()},
    "measurements/partners/*.json": {"success_rate": (), "outcomes": (), "n": (),
                                     "crossed": ()},
    # a validation walk may have been stopped (walking.walk_until_failures): no
    # success_rate then, and crossed is None
    "measurements/validation/*.json": {"outcomes": (), "n": (), "crossed": ()},
    "measurements/mfpt/*.json": {"mfpt": (), "ci_low": (), "ci_high": (), "falls": (),
                                 "steps": (), "walks": (), "outcomes": (), "settled": ()},
    # the draws of ``mfpt-held-out`` (experiments.held_out), kept in the run directory
    "measurements/mfpt_held_out/*.json": {"mfpt": (), "falls": (), "steps": ()},
    "measurements/*.json": {"name": (), "incline": (), "margins": ("lower", "upper")},
}


def _matches(relpath: str, pattern: str) -> bool:
    """Whether ``relpath`` matches ``pattern`` folder by folder (a ``*`` stays within one
    folder: ``measurements/*.json`` is a margins piece, not any JSON below it)."""
    parts, wanted = relpath.replace(os.sep, "/").split("/"), pattern.split("/")
    return len(parts) == len(wanted) and all(
        fnmatch.fnmatch(part, want) for part, want in zip(parts, wanted, strict=True))


class RunDirBusy(InputError):
    """The run directory is held by another run (its lock)."""


class DamagedPiece(InputError):
    """A file of the run directory cannot be read back (one line naming it)."""


def _host() -> str:
    return socket.gethostname()


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this host."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


class _Lock:
    """``DIR/.lock``: created with ``O_EXCL``, holding ``{"pid", "host", "started"}``."""

    def __init__(self, path: str):
        self.path = path
        self.held = False
        self.took_over: dict | None = None

    def _read(self) -> dict | None:
        # a lock is written right after its O_EXCL creation: give the writer a moment
        for _ in range(5):
            try:
                with open(self.path, encoding="utf-8") as fh:
                    data = json.load(fh)
                if isinstance(data, dict) and isinstance(data.get("pid"), int):
                    return data
            except FileNotFoundError:
                return {}
            except (OSError, ValueError):
                pass
            time.sleep(0.1)
        return None

    def acquire(self) -> None:
        mine = {"pid": os.getpid(), "host": _host(),
                "started": time.strftime("%Y-%m-%d %H:%M:%S")}
        folder = os.path.dirname(self.path)
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                holder = self._read()
                if holder == {}:  # released meanwhile
                    continue
                if holder is None:
                    raise RunDirBusy(f"{folder} is locked by {self.path}, which is unreadable; "
                                     "remove it if no run is using the directory") from None
                if holder.get("host") == mine["host"] and holder["pid"] == mine["pid"]:
                    # held in this process: by a RunDir still open, or by one dropped but
                    # not yet collected (a reference cycle); collect, then look again
                    gc.collect()
                    if not os.path.exists(self.path):
                        continue
                if holder.get("host") == mine["host"] and not _alive(holder["pid"]):
                    self.took_over = holder
                    try:
                        os.unlink(self.path)
                    except FileNotFoundError:
                        pass
                    continue
                raise RunDirBusy(
                    f"{folder} is in use by another run (pid {holder['pid']} on "
                    f"{holder.get('host')}, since {holder.get('started')}); wait for it to "
                    "finish or use another --out") from None
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                json.dump(mine, fh)
            self.held = True
            return
        raise RunDirBusy(f"{folder}: another run keeps taking its lock; use another --out")

    def release(self) -> None:
        if not self.held:
            return
        self.held = False
        try:
            with open(self.path, encoding="utf-8") as fh:
                ours = json.load(fh).get("pid") == os.getpid()
        except (OSError, ValueError, AttributeError):
            ours = False
        if ours:
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass


def damaged(out: str, relpath: str, problem: str) -> DamagedPiece:
    """The one-line error of piece ``relpath`` of run directory ``out``: what is wrong,
    and what to do."""
    what = ("delete the run directory, or this file alone if the run's options are "
            "unchanged" if relpath == "config.json" else "delete it and rerun to recompute it")
    return DamagedPiece(f"{os.path.join(out, relpath)} is damaged ({problem}); {what}")


def load_piece(out: str, relpath: str) -> Any:
    """JSON piece ``relpath`` of run directory ``out``, checked against
    :data:`JSON_PIECES`; :class:`DamagedPiece` if it cannot be read or lacks what is read
    back from it."""
    path = os.path.join(out, relpath)
    try:
        data = config_mod.load_json(path)
    except InputError as exc:
        problem = str(exc).removeprefix(path).lstrip(": ").removeprefix("is ")
        raise damaged(out, relpath, problem) from None
    spec = next((spec for pattern, spec in JSON_PIECES.items()
                 if _matches(relpath, pattern)), {})
    problem = _missing(data, spec)
    if problem is None and relpath == TIMINGS and not all(
            isinstance(p, dict) for p in (data["parts"] if isinstance(data["parts"], list)
                                          else [None])):
        problem = "'parts' is not a list of objects"
    if problem:
        raise damaged(out, relpath, problem)
    return data


def _missing(data: Any, spec: dict[str, tuple[str, ...]]) -> str | None:
    """First key of ``spec`` that ``data`` lacks (``"margins.lower"``), or None."""
    if not isinstance(data, dict):
        return f"holds a JSON {type(data).__name__}, expected an object"
    for key, inner in spec.items():
        if key not in data:
            return f"lacks {key!r}"
        if inner:
            if not isinstance(data[key], dict):
                return f"{key!r} is not an object"
            for sub in inner:
                if sub not in data[key]:
                    return f"lacks {key + '.' + sub!r}"
    return None


class RunDir:
    """One run directory: paths, the log, progress bars, phase timings, cached pieces.

    Opening it takes the directory's lock, removes the temporary files of an
    interrupted run and checks every piece already there (see the module docstring);
    the lock is released by :meth:`close` (or ``with RunDir(...)``), when the object is
    dropped, at exit, or when the process is interrupted.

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
        self._open_phases: dict[str, float] = {}
        self._compiles = profiling.counter()
        self.phase_profile: dict[str, profiling.Profile] = {}
        if os.path.exists(out) and not os.path.isdir(out):
            raise InputError(f"{out} exists and is not a directory")
        os.makedirs(out, exist_ok=True)
        lock = _Lock(self.path(LOCK))
        lock.acquire()
        ref = weakref.ref(self)

        def on_interrupt() -> None:
            try:
                run = ref()
                if run is not None and hasattr(run, "_part"):
                    run._save_timings()
            finally:
                lock.release()

        unregister = interrupts.register(on_interrupt)
        self._close = weakref.finalize(self, lambda: (unregister(), lock.release()))
        try:
            if lock.took_over:
                self._warn(f"took over the stale lock of pid {lock.took_over['pid']} "
                           f"(started {lock.took_over.get('started')}, no longer running)")
            self._remove_temporaries()
            self._check_config()
            self._check_pieces()
            os.makedirs(os.path.join(out, "rings"), exist_ok=True)
            os.makedirs(os.path.join(out, "measurements"), exist_ok=True)
            self._parts = load_piece(self.out, TIMINGS)["parts"] if os.path.exists(
                self.path(TIMINGS)) else []
        except BaseException:
            self.close()
            raise
        self._t0 = time.perf_counter()
        self._part = {"started": time.strftime("%Y-%m-%d %H:%M:%S")}

    def close(self) -> None:
        """Release the lock (idempotent)."""
        self._close()

    def __enter__(self) -> RunDir:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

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
        """Context manager adding the wall time of its block to ``phase_s[phase]`` (and
        recording the part in ``timings.json``); after the block the freed heap goes back
        to the operating system (:func:`manifold_control.memory.trim_heap`), so a process
        that runs one phase or seed after another does not keep every earlier one's
        peak."""
        run = self

        class _Timer:
            def __enter__(self):
                self.before = run._compiles.snapshot()
                run._open_phases[phase] = time.perf_counter()

            def __exit__(self, *exc):
                t = run._open_phases.pop(phase)
                run.phase_s[phase] = run.phase_s.get(phase, 0.0) + time.perf_counter() - t
                spent = run._compiles.snapshot() - self.before
                run.phase_profile[phase] = run.phase_profile.get(phase, profiling.Profile()) \
                    + spent
                run._save_timings()
                memory.trim_heap()

        return _Timer()

    def _part_record(self, total: float | None = None) -> dict:
        """This part's timings: phases (open ones up to now) and total."""
        now = time.perf_counter()
        phases = dict(self.phase_s)
        for phase, t in self._open_phases.items():
            phases[phase] = phases.get(phase, 0.0) + now - t
        return {**self._part, **phases, "total": now - self._t0 if total is None else total}

    def _save_timings(self, total: float | None = None) -> None:
        terrain_mod.write_json_atomic(self.path(TIMINGS),
                                      {"parts": [*self._parts, self._part_record(total)]})

    def wall_s(self, total: float | None = None) -> dict:
        """Wall times summed over every part of the run (each resume is a part), per phase
        and ``total``, with ``parts``: each part's own. ``total``: this part's (default:
        since the directory opened)."""
        parts = [*self._parts, self._part_record(total)]
        self._save_timings(total)
        summed: dict[str, Any] = {}
        for part in parts:
            for key, value in part.items():
                if key != "started" and isinstance(value, (int, float)):
                    summed[key] = summed.get(key, 0.0) + value
        total_s = summed.pop("total")
        return {**summed, "total": total_s, "parts": parts}

    # --- reading back -----------------------------------------------------------------------
    def _warn(self, message: str) -> None:
        self.log(f"warning: {message}")
        print(f"warning: {self.out}: {message}", file=sys.stderr)

    def _remove_temporaries(self) -> None:
        removed = 0
        for folder, _, names in os.walk(self.out):
            for name in names:
                if any(fnmatch.fnmatch(name, pattern) for pattern in TEMPORARY):
                    os.unlink(os.path.join(folder, name))
                    removed += 1
        if removed:
            self.log(f"removed {removed} temporary file(s) of an interrupted run")

    def _check_pieces(self) -> None:
        """Every piece a run reads back, checked before any work (module docstring)."""
        for folder, _, names in sorted(os.walk(self.out)):
            for name in sorted(names):
                relpath = os.path.relpath(os.path.join(folder, name), self.out)
                if relpath.endswith(".json") and any(_matches(relpath, p) for p in JSON_PIECES):
                    load_piece(self.out, relpath)
                elif _matches(relpath, "rings/*.npz"):
                    self._read_ring(relpath)
                elif relpath == "rough_terrain.json":
                    try:
                        terrain_mod.load(self.path(relpath))
                    except InputError as exc:
                        raise damaged(self.out, relpath, str(exc).split(": ", 1)[-1]) from None

    def _read_ring(self, relpath: str) -> files.ControllerFile:
        path = self.path(relpath)
        try:
            stored = files.load_controller(path, walker=self.walker_name)
        except InputError as exc:
            raise damaged(self.out, relpath, str(exc).removeprefix(
                f"controller file {path}: ")) from None
        info = stored.metadata["info"]
        n = int(stored.metadata["n_state"])
        start = info.get("start_state")
        if not (isinstance(info.get("incline"), (int, float))
                and isinstance(info.get("iteration"), int) and isinstance(start, list)
                and len(start) == n and all(isinstance(v, (int, float)) for v in start)
                and math.isfinite(info["incline"])):
            raise damaged(self.out, relpath, "info lacks a finite incline, an integer "
                          f"iteration or a start_state of {n} numbers")
        return stored

    def _check_config(self) -> None:
        """Write ``config.json``, or check that it holds this configuration. Settings the
        configuration names in ``LATER_SETTINGS`` (added after runs were made with it, and
        read only by phases that come after every older one) may be missing from a
        stored configuration: the run then resumes with today's values, written in.
        Settings named in a part's ``ADDED_AT_DEFAULT`` may be missing too where today's
        value is the default (:func:`config.with_added_defaults`)."""
        path = self.path("config.json")
        data = config_mod.to_dict(self.config)
        if os.path.exists(path):
            stored = config_mod.with_added_defaults(self.config,
                                                    load_piece(self.out, "config.json"))
            later = [k for k in getattr(self.config, "LATER_SETTINGS", ())
                     if isinstance(stored, dict) and k not in stored and k in data]
            if later and {k: v for k, v in data.items() if k not in later} == stored:
                terrain_mod.write_json_atomic(path, data)
                self.log(f"config.json gained the settings {', '.join(later)}")
                return
            if stored != data:
                raise InputError(f"{self.out} holds a run with a different configuration; "
                                 "use another --out or the same options")
            return
        terrain_mod.write_json_atomic(path, data)

    def cached_json(self, relpath: str, compute: Callable[[], dict],
                    current: Callable[[dict], bool] | None = None) -> dict:
        """The JSON at ``relpath`` if a previous run wrote it (and ``current`` accepts it:
        a piece measured by an older rule is measured again, logged), else ``compute()``
        written atomically there."""
        path = self.path(relpath)
        if os.path.exists(path):
            data = load_piece(self.out, relpath)
            if current is None or current(data):
                return data
            self.log(f"{relpath} was measured by an older rule: measured again")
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
            return (load_piece(self.out, os.path.relpath(path, self.out))["stopped"]
                    if os.path.exists(path) else None)

        def save(why: str) -> None:
            terrain_mod.write_json_atomic(path, {"stopped": why})

        return load, save

    def load_ring(self, name: str) -> ring_mod.Ring | None:
        """The ring ``rings/NAME.npz`` of a previous run, or ``None``."""
        relpath = os.path.join("rings", f"{name}.npz")
        if not os.path.exists(self.path(relpath)):
            return None
        stored = self._read_ring(relpath)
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
        floquet = {"multipliers": [float(abs(v)) for v in cyc.multipliers],
                   "stable": cyc.stable, "period": cyc.period, "step_length": cyc.step_length,
                   "speed": cyc.speed, "cost": cyc.effort / cyc.step_length,
                   "fixed_point": [float(v) for v in cyc.fixed_point]}
    except limit_cycle.NoLimitCycle as exc:
        floquet = {"multipliers": None, "stable": False, "note": str(exc)}
    return {"incline": incline, "margins": m.to_json(), **floquet}
