"""Where a sweep's seeds run: local spawned processes, or Ray tasks on a cluster.

Both run the same task function (:func:`manifold_control.experiments.sweep.run_seed`)
on the same picklable task, so a seed's result does not depend on the backend.

* ``local`` (default): a pool of worker processes, one per core unless told otherwise,
  **spawned** (JAX is not fork-safe), each running whole seeds with ``cores //
  processes`` threads. A worker dies with the sweep (``PR_SET_PDEATHSIG`` on Linux), so
  a killed sweep leaves no orphan holding a seed's lock.
* ``ray``: one Ray task per seed (``num_cpus`` = its threads, 1 by default) on an
  existing cluster (``address``: ``HOST:PORT`` of ``ray start --head``, ``ray://HOST:PORT``
  for Ray Client, or ``auto``), or on a Ray instance the sweep starts on this machine and
  shuts down (no dashboard). Ray is an extra (``pip install "manifold-control[ray]"``),
  imported only here. The sweep directory must be one path that every node reaches
  (shared storage), and every node needs this package installed.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import socket
import sys
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from tqdm import tqdm

from manifold_control.errors import InputError

NAMES = ("local", "ray")
#: seconds to wait for a cluster's address to answer
CONNECT_TIMEOUT_S = 5.0


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
        os.cpu_count() or 1)


def _die_with_parent() -> None:
    """Pool initializer: end this worker when the process that started it ends."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PDEATHSIG


class LocalBackend:
    """Spawned worker processes on this machine."""

    def __init__(self, processes: int | None, tasks: int):
        cores = _cores()
        self.processes = max(1, min(processes or cores, max(tasks, 1)))
        self.threads = max(1, cores // self.processes)

    def run(self, fn: Callable[[Any], Any], tasks: Sequence[Any], *, progress: bool,
            done: int, total: int) -> None:
        """``fn(task)`` for every task; the first error stops the others and is raised."""
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(self.processes, initializer=_die_with_parent) as pool, \
                tqdm(total=total, initial=done, desc="seeds", unit="seed",
                     disable=not progress) as bar:
            for _ in pool.imap_unordered(fn, tasks, chunksize=1):
                bar.update(1)

    def close(self) -> None:
        pass


def _check_address(address: str) -> None:
    """``address`` answers (a TCP connection), unless it is ``auto``."""
    if address == "auto":
        return
    hostport = address.removeprefix("ray://")
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise InputError(f"--address {address}: expected HOST:PORT, ray://HOST:PORT or auto")
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise InputError(f"--address {address}: no Ray cluster answers there "
                         f"({exc.strerror or exc})") from None


class RayBackend:
    """One Ray task per seed."""

    def __init__(self, address: str | None, processes: int | None):
        try:
            import ray
        except ImportError:
            raise InputError("--backend ray needs Ray: pip install "
                             "\"manifold-control[ray]\"") from None
        self.ray = ray
        self.threads = 1
        try:
            if address:
                ray.init(address=address, log_to_driver=False, logging_level="ERROR")
            else:
                ray.init(num_cpus=processes or _cores(), include_dashboard=False,
                         log_to_driver=False, logging_level="ERROR")
        except Exception as exc:  # Ray raises several kinds; all mean "no cluster here"
            msg = (str(exc).splitlines() or [type(exc).__name__])[0]
            raise InputError(f"--address {address}: cannot start Ray: {msg}" if address
                             else f"cannot start a local Ray instance: {msg}") from None

    def run(self, fn: Callable[[Any], Any], tasks: Sequence[Any], *, progress: bool,
            done: int, total: int) -> None:
        """``fn(task)`` as one Ray task per task; the first error cancels the others and
        is raised as the task's own exception."""
        ray = self.ray
        remote = ray.remote(num_cpus=self.threads, max_retries=0)(fn)
        pending = [remote.remote(t) for t in tasks]
        try:
            with tqdm(total=total, initial=done, desc="seeds", unit="seed",
                      disable=not progress) as bar:
                while pending:
                    ready, pending = ray.wait(pending, num_returns=1)
                    try:
                        ray.get(ready[0])
                    except ray.exceptions.RayTaskError as exc:
                        cause = getattr(exc, "cause", None)
                        raise (cause if isinstance(cause, BaseException) else exc) from None
                    bar.update(1)
        except BaseException:
            for ref in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
            raise

    def close(self) -> None:
        self.ray.shutdown()


def validate(name: str, address: str | None = None) -> None:
    """Refuse an unknown backend, an ``address`` without Ray, or an address where nothing
    answers (:class:`InputError`), without starting anything."""
    if name not in NAMES:
        raise InputError(f"unknown backend {name!r} (choose from {', '.join(NAMES)})")
    if address and name != "ray":
        raise InputError("--address applies to --backend ray only")
    if address:
        _check_address(address)


@contextlib.contextmanager
def open_backend(name: str, *, address: str | None = None, processes: int | None = None,
                 tasks: int = 1) -> Iterator[LocalBackend | RayBackend]:
    """The backend ``name`` (``local`` or ``ray``), closed (Ray shut down) on exit."""
    validate(name, address)
    backend = LocalBackend(processes, tasks) if name == "local" else RayBackend(address,
                                                                                processes)
    try:
        yield backend
    finally:
        backend.close()
