"""Mean first passage time (MFPT) of a controller on stochastic terrain.

The MFPT is the expected number of strides before the first fall (the falling stride
included) on terrain drawn from a stated distribution (Byl & Tedrake, "Metastable
walking machines", IJRR 28(8), 2009). Two estimators:

* :func:`monte_carlo`: many walks, batched, each until its first failure or a stride cap,
  on fresh terrain. With F failures in S strides the per-stride failure rate is F / S
  with an exact Poisson interval, and the MFPT is S / F
  (:func:`manifold_control.analysis.markov.mfpt_interval`).
* :func:`mesh`: Saglam & Byl's meshed Markov chain ("Meshing hybrid zero dynamics for
  rough terrain walking", ICRA 2015). The post-impact states reached from the
  controller's cycle are meshed in scaled coordinates: every round simulates one stride
  from every new mesh point for every terrain bin (one batched call) and adds each landing
  farther than ``spacing`` from every mesh point as a new point, until a round adds none.
  Each landing then goes to its nearest mesh point (or to F when the stride fails); the
  chain's algebra (:mod:`manifold_control.analysis.markov`) gives the MFPT from every
  cell, ``lambda_2`` and the system MFPT ``1 / (1 - lambda_2)``. On the ``walk`` terrain the
  incline level under the stance foot is part of the state.

Both estimators step the walker one stride at a time through :class:`Strides`, a batched
call of :func:`manifold_control.simulate.rollout_batch` over grounds of the shape of
:func:`manifold_control.stochastic_terrain.stride_ground` (stance foot at the origin);
the mesh's rounds use :meth:`Strides.on_grounds`, one integrated flow per mesh point for
all its bins (:func:`manifold_control.simulate.first_impacts`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from manifold_control import simulate
from manifold_control import stochastic_terrain as st
from manifold_control import terrain as terrain_mod
from manifold_control.analysis import markov
from manifold_control.walkers import base

#: time bound of one stride (s); a stride without heel strike by then is ``no_impact``
STRIDE_SECONDS = 2.0
#: inclines of the Monte Carlo stride grounds: the current tile and the next two
_SEGMENTS = 3


# --- one batched stride -------------------------------------------------------------------
@dataclass(frozen=True)
class StrideBatch:
    """Result of strides from post-impact states, one per row."""

    x: np.ndarray  #: (B, n) post-impact state after the stride (NaN where it failed)
    ok: np.ndarray  #: (B,) bool: a heel strike, walker still up
    outcome: np.ndarray  #: (B,) outcome code (``base.RUNNING`` where ok)
    dx: np.ndarray  #: (B,) stance-foot advance (m), 0 where failed
    dt: np.ndarray  #: (B,) stride time (s)


@dataclass(frozen=True)
class Strides:
    """Batched strides of one controller; batches are cut into pieces of ``chunk`` rows
    (the last one padded, a single row too, as in :func:`settle`) so that every call
    reuses one compiled program, and the pieces run on ``threads`` threads at once
    (default: one per CPU core; a compiled call runs without Python's lock, so the pieces
    of one batch use every core).

    ``chunk`` ``None`` picks :func:`default_chunk`: a piece runs until its slowest stride
    ends, so costly strides go in small pieces."""

    walker: base.Walker
    policy: simulate.Policy
    params: Any
    dt: float = simulate.SimOptions().dt
    seconds: float = STRIDE_SECONDS
    chunk: int | None = None
    threads: int = field(default_factory=lambda: os.cpu_count() or 1)

    def __post_init__(self) -> None:
        if self.chunk is None:
            object.__setattr__(self, "chunk", default_chunk(self.params))

    @property
    def options(self) -> simulate.SimOptions:
        return simulate.SimOptions(dt=self.dt, max_step_time=self.seconds, max_impacts=1,
                                   stop_after=1, early_exit=True)

    def _pieces(self, piece: Callable[..., tuple], chunk: int,
                *arrays: np.ndarray) -> list[np.ndarray]:
        """``piece`` on every ``chunk`` rows of ``arrays`` (padded with copies of the last
        row to ``chunk``, told how many rows are real: ``lanes``), on ``threads`` threads;
        its columns."""
        def padded(cut: slice) -> tuple:
            rows = arrays[0][cut].shape[0]
            take = np.concatenate([np.arange(rows), np.full(chunk - rows, rows - 1)])
            return tuple(np.asarray(c)[:rows]
                         for c in piece(*(a[cut][take] for a in arrays), lanes=rows))

        cuts = [slice(s, s + chunk) for s in range(0, arrays[0].shape[0], chunk)]
        if self.threads > 1 and len(cuts) > 1:
            with ThreadPoolExecutor(min(self.threads, len(cuts))) as pool:
                out = list(pool.map(padded, cuts))
        else:
            out = [padded(c) for c in cuts]
        return [np.concatenate(c) for c in zip(*out, strict=True)]

    def _strides(self, x: np.ndarray, xs: np.ndarray, ys: np.ndarray, *, lanes: int) -> tuple:
        res = simulate.rollout_batch(
            self.walker, self.policy, self.params, jnp.asarray(x),
            ground=terrain_mod.Terrain(jnp.asarray(xs), jnp.asarray(ys)),
            seconds=self.seconds + 2 * self.dt, options=self.options, batch_ground=True,
            lanes=lanes)
        return (res.outcome, res.n_impacts, res.impacts.x_post[:, 0],
                res.impacts.foot[:, 0, 0], res.impacts.time[:, 0])

    def _first_impacts(self, x: np.ndarray, xs: np.ndarray, ys: np.ndarray, *,
                       lanes: int) -> tuple:
        res = simulate.first_impacts(
            self.walker, self.policy, self.params, jnp.asarray(x),
            grounds=terrain_mod.Terrain(jnp.asarray(xs), jnp.asarray(ys)),
            seconds=self.seconds + 2 * self.dt, options=self.options, lanes=lanes)
        return res.outcome, res.n_impacts, res.x_post, res.foot[..., 0], res.time

    def __call__(self, x: np.ndarray, ground: Any) -> StrideBatch:
        """One stride from every row of ``x`` (B, n) on the matching ground (B, K)."""
        xs, ys = (np.asarray(a, dtype=float) for a in ground)
        return _stride_batch(*self._pieces(self._strides, self.chunk,
                                           np.asarray(x, dtype=float), xs, ys))

    def on_grounds(self, x: np.ndarray, grounds: Any) -> StrideBatch:
        """One stride from every row of ``x`` (C, n) on each of its grounds (C, G, K):
        arrays (C, G, ...). The numbers of :meth:`__call__` on every (row, ground) pair,
        for one integrated flow per row (:func:`manifold_control.simulate.first_impacts`);
        a piece holds ``chunk`` rows of ``x``, fewer where their (row, ground) pairs
        would exceed :data:`MAX_PAIRS`."""
        xs, ys = (np.asarray(a, dtype=float) for a in grounds)
        chunk = max(1, min(self.chunk, MAX_PAIRS // xs.shape[1]))
        return _stride_batch(*self._pieces(self._first_impacts, chunk,
                                           np.asarray(x, dtype=float), xs, ys))


def _stride_batch(code: np.ndarray, n_impacts: np.ndarray, x_post: np.ndarray,
                  foot: np.ndarray, time_: np.ndarray) -> StrideBatch:
    """:class:`StrideBatch` of a stride's outcome, impact count, post-impact state, new
    stance foot (x) and impact time: NaN/0 where the stride failed, ``no_impact`` where
    the walker kept walking without a heel strike."""
    hit = n_impacts >= 1
    ok = hit & (code == base.RUNNING)
    code = np.where(~hit & (code == base.RUNNING), base.NO_IMPACT, code)
    return StrideBatch(np.where(ok[..., None], x_post, np.nan), ok, code,
                       np.where(ok, foot, 0.0), np.where(ok, time_, 0.0))


#: (row, ground) pairs of one piece of :meth:`Strides.on_grounds`, as many as the former
#: default pieces of one stride per row. With two threads, pieces of 1,600 pairs (64
#: passive-walker points x 25 bins of the ``walk`` terrain) hung in XLA's CPU runtime,
#: both executions waiting, while 832 and fewer ran (not understood; one thread ran)
MAX_PAIRS = 256
#: a manifold controller at least this large (PEs x (n + 1) x m gains) strides in
#: pieces of :data:`SMALL_CHUNK` rows, any other controller in :data:`CHUNK`
LARGE_CONTROLLER = 4000
CHUNK, SMALL_CHUNK = 64, 16


def default_chunk(params: Any) -> int:
    """Rows per compiled stride call for a controller's parameters.

    A piece of a batch runs until its slowest stride ends (a lane that ends early idles),
    and its intermediates grow with rows x PEs; small pieces waste less but pay the call
    overhead more often. Measured on mesh rounds (two threads, 10 ms steps): the passive
    compass gait and a 75-PE ring are fastest at 64 rows (4,650 and 4,810 strides/s;
    4,630 and 4,260 at 256), the 1,650-PE compass composite at 16 (439 strides/s, against
    311 at 64 and 176 at 256); see ``docs/mfpt.md``.
    """
    gains = getattr(params, "gains", None)
    large = gains is not None and np.size(gains) >= LARGE_CONTROLLER
    return SMALL_CHUNK if large else CHUNK


def settle(strides: Strides, x0: Any, incline: float, count: int = 30) -> np.ndarray:
    """Post-impact state after ``count`` strides from ``x0`` on the constant ``incline``
    (the controller's cycle there, for a stable gait); ``x0`` when a stride fails."""
    return settled(strides, x0, incline, count)[0]


def settled(strides: Strides, x0: Any, incline: float, count: int = 30
            ) -> tuple[np.ndarray, bool]:
    """:func:`settle`, and whether every stride succeeded (False: ``x0`` came back)."""
    x, ok = _settle_rows(strides, np.asarray(x0, dtype=float)[None], np.array([incline]),
                         count)
    return x[0], bool(ok[0])


def _settle_rows(strides: Strides, x0s: np.ndarray, inclines: np.ndarray, count: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Row i walks ``count`` strides from ``x0s[i]`` on ``inclines[i]``: the final states
    (a row that failed gets its start back) and which rows never failed."""
    x, ok = x0s.copy(), np.ones(len(x0s), bool)
    ground = st.slope_ground(np.asarray(inclines, dtype=float))
    for _ in range(count):
        res = strides(x, ground)
        ok &= res.ok
        if not ok.any():
            break
        x = np.where(ok[:, None], res.x, x)
    return np.where(ok[:, None], x, x0s), ok


def settled_levels(strides: Strides, x0: Any, levels: Any, count: int = 30
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The controller's steady state on every incline of ``levels`` (in order), by
    continuation: the middle level(s) are settled from ``x0``, then outward one level at
    a time, each from its inner neighbour's settled state (both arms in one batch),
    ``count`` strides per level, as on a terrain whose incline changes one level at a
    time. A level whose inner neighbour has no steady state is settled from ``x0``
    itself (a ring trained far from the middle has steady states near its own incline).
    Returns ``(states (L, n), ok (L,))``; a level the controller cannot walk gets ``x0``
    and ``ok`` False."""
    x0 = np.asarray(x0, dtype=float)
    levels = np.asarray(levels, dtype=float)
    states, ok = np.tile(x0, (levels.size, 1)), np.zeros(levels.size, bool)
    middle = 0.5 * (levels.size - 1)
    offset = np.arange(levels.size) - middle
    rank = np.floor(np.abs(offset)).astype(int)
    inner = np.where(offset < 0, np.arange(levels.size) + 1, np.arange(levels.size) - 1)
    for r in range(int(rank.max()) + 1 if levels.size else 0):
        rows = np.nonzero(rank == r)[0]
        reached = ok[inner[rows]] if r else np.zeros(rows.size, bool)
        starts = np.where(reached[:, None], states[inner[rows]], x0)
        x, ok[rows] = _settle_rows(strides, starts, levels[rows], count)
        states[rows] = np.where(ok[rows][:, None], x, x0)
    return states, ok


# --- Monte Carlo --------------------------------------------------------------------------
class _IidGrounds:
    """Per-walk terrain of :class:`~manifold_control.stochastic_terrain.IidSlopes`."""

    def __init__(self, model: st.IidSlopes, slots: int):
        self.model = model

    def reset(self, slots: np.ndarray, rng: np.random.Generator) -> None:
        """Fresh terrain for the walks in ``slots`` (i.i.d.: nothing to keep); the walks
        start from the common start state."""

    def grounds(self, feet: np.ndarray, rng: np.random.Generator):
        """Ground of the next stride of every walk, relative to its stance foot."""
        return st.slope_ground(self.model.sample(rng, feet.shape[0]))


class _WalkGrounds:
    """Per-walk realized tiles of :class:`~manifold_control.stochastic_terrain.InclineWalk`,
    extended as the walk goes (stationary start, no end). With ``starts`` (one state per
    level), a walk starts from the state of its first tile's level."""

    _BLOCK = 256

    def __init__(self, model: st.InclineWalk, slots: int, starts: np.ndarray | None = None):
        self.model, self.starts = model, starts
        self.ends = [np.zeros(0)] * slots  # tile end positions (m, from the walk's start)
        self.levels = [np.zeros(0, dtype=int)] * slots

    def reset(self, slots: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
        """Fresh terrain for the walks in ``slots``; their start states (None: the
        common one)."""
        for s in slots:
            self.ends[s], self.levels[s] = np.zeros(0), np.zeros(0, dtype=int)
            self._extend(s, rng)
        if self.starts is None:
            return None
        return self.starts[[int(self.levels[s][0]) for s in slots]]

    def _extend(self, s: int, rng: np.random.Generator) -> None:
        start = None if self.levels[s].size == 0 else int(self.levels[s][-1])
        lengths, idx = self.model.realize(rng, self._BLOCK + 1, start)
        if start is not None:  # the walk goes on from the last tile: drop the repeat
            lengths, idx = lengths[1:], idx[1:]
        else:
            lengths, idx = lengths[:-1], idx[:-1]
        origin = self.ends[s][-1] if self.ends[s].size else 0.0
        self.ends[s] = np.concatenate([self.ends[s], origin + np.cumsum(lengths)])
        self.levels[s] = np.concatenate([self.levels[s], idx])

    def grounds(self, feet: np.ndarray, rng: np.random.Generator):
        before, mid, after = (np.empty(feet.shape[0]) for _ in range(3))
        b1, b2 = np.empty(feet.shape[0]), np.empty(feet.shape[0])
        lv = self.model.levels
        for s, f in enumerate(feet):
            while self.ends[s].size < 3 or self.ends[s][-3] <= f:
                self._extend(s, rng)
            i = int(np.searchsorted(self.ends[s], f, side="right"))
            before[s], mid[s], after[s] = lv[self.levels[s][i:i + 3]]
            b1[s], b2[s] = self.ends[s][i] - f, self.ends[s][i + 1] - f
        return st.stride_ground(before, mid, after, b1, b2)


def _grounds_for(model: st.Model, slots: int, level_starts: np.ndarray | None = None):
    if isinstance(model, st.IidSlopes):
        return _IidGrounds(model, slots)
    return _WalkGrounds(model, slots, level_starts)


@dataclass
class MonteCarlo:
    """Monte Carlo MFPT: every count, the rate and the MFPT with their intervals."""

    falls: int  #: walks that ended in a failure (any outcome but ``cap``)
    steps: int  #: strides attempted over all walks, failing strides included
    walks: int  #: walks finished or cut off
    per_step_failure: float
    failure_interval: tuple[float, float]
    mfpt: float
    ci_low: float
    ci_high: float
    distance: float  #: mean distance walked per failure (m)
    time: float  #: mean time walked per failure (s)
    outcomes: dict[str, int]
    step_cap: int
    seed: int
    wall_s: float
    budget_hit: bool = False

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["failure_interval"] = list(self.failure_interval)
        return {"method": "montecarlo", **_finite_json(d)}


def _finite_json(d: dict) -> dict:
    """inf/NaN become None (JSON has no infinity)."""
    def fix(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, list):
            return [fix(u) for u in v]
        if isinstance(v, dict):
            return {k: fix(u) for k, u in v.items()}
        return v
    return fix(d)


StepFn = Callable[[np.ndarray, np.ndarray, np.random.Generator], StrideBatch]


def walks_until_failure(step: StepFn, x0: np.ndarray, *, walks: int, batch: int,
                        step_cap: int, seed: int, reset: Callable | None = None,
                        time_budget: float | None = None, stride_budget: int | None = None,
                        progress: bool = False, confidence: float = 0.95) -> MonteCarlo:
    """The Monte Carlo loop, for any stride function ``step(x, feet, rng)``.

    ``batch`` walks go at once; a walk ends at its first failed stride or after
    ``step_cap`` strides (outcome ``cap``), and its slot starts a fresh walk from ``x0``
    (``reset(slots, rng)`` draws fresh terrain, and may return the walks' own start
    states in place of ``x0``) until ``walks`` walks have started. With
    ``time_budget`` (s) the loop stops when it is spent, with ``stride_budget`` when that
    many strides have been taken (reproducible, unlike a time budget); walks under way
    then count with the strides they took (``budget_hit``; the Poisson rate needs only
    the failures and the strides walked). All randomness comes from
    ``numpy.random.default_rng(seed)``.
    """
    from tqdm import tqdm

    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    x0 = np.asarray(x0, dtype=float)
    slots = min(batch, walks)
    x = np.tile(x0, (slots, 1))
    feet = np.zeros(slots)
    n_steps = np.zeros(slots, dtype=np.int64)
    dist, tim = np.zeros(slots), np.zeros(slots)
    active = np.ones(slots, bool)
    if reset is not None and (first := reset(np.arange(slots), rng)) is not None:
        x = np.array(first, dtype=float)
    started, falls, steps, finished = slots, 0, 0, 0
    tot_dist = tot_time = 0.0
    outcomes: dict[str, int] = {}
    budget_hit = False
    with tqdm(total=walks, desc="mfpt montecarlo", unit="walk", file=sys.stderr,
              disable=not progress) as bar:
        while active.any():
            spent = steps + int(n_steps[active].sum())
            if ((time_budget is not None and time.perf_counter() - t0 > time_budget)
                    or (stride_budget is not None and spent >= stride_budget)):
                budget_hit = True
                steps += int(n_steps[active].sum())
                tot_dist += float(dist[active].sum())
                tot_time += float(tim[active].sum())
                finished += int(active.sum())
                outcomes["budget"] = int(active.sum())
                break
            res = step(x, feet, rng)
            n_steps += active
            dist += np.where(active, res.dx, 0.0)
            tim += np.where(active, res.dt, 0.0)
            feet = feet + res.dx
            x = np.where(res.ok[:, None], res.x, x)
            failed = active & ~res.ok
            capped = active & res.ok & (n_steps >= step_cap)
            done = np.nonzero(failed | capped)[0]
            for s in done:
                name = "cap" if capped[s] else base.OUTCOME_NAMES[int(res.outcome[s])]
                outcomes[name] = outcomes.get(name, 0) + 1
            falls += int(failed.sum())
            steps += int(n_steps[done].sum())
            tot_dist += float(dist[done].sum())
            tot_time += float(tim[done].sum())
            finished += done.size
            bar.update(done.size)
            new = done[: max(0, walks - started)]
            active[done[new.size:]] = False
            if new.size:
                started += new.size
                x[new], feet[new], n_steps[new], dist[new], tim[new] = x0, 0.0, 0, 0.0, 0.0
                if reset is not None and (fresh := reset(new, rng)) is not None:
                    x[new] = fresh
    est, lo, hi = markov.mfpt_interval(falls, steps, confidence)
    return MonteCarlo(falls, steps, finished, falls / steps if steps else math.nan,
                      markov.failure_interval(falls, steps, confidence), est, lo, hi,
                      tot_dist / falls if falls else math.inf,
                      tot_time / falls if falls else math.inf,
                      dict(sorted(outcomes.items())), step_cap, seed,
                      time.perf_counter() - t0, budget_hit)


def monte_carlo(strides: Strides, x0: Any, model: st.Model, *, walks: int = 1024,
                step_cap: int = 10_000, batch: int = 512, seed: int | None = None,
                time_budget: float | None = None, stride_budget: int | None = None,
                progress: bool = False, level_starts: np.ndarray | None = None
                ) -> MonteCarlo:
    """Monte Carlo MFPT of a controller from post-impact state ``x0`` on ``model``
    (fresh terrain per walk, seeded by ``seed``, default the model's own; ``batch`` walks
    at a time). ``level_starts`` (``walk`` terrain): one start state per incline level,
    each walk starting from its first tile's (:func:`settled_levels`)."""
    grounds = _grounds_for(model, min(batch, walks), level_starts)

    def step(x, feet, rng):
        return strides(x, grounds.grounds(feet, rng))

    return walks_until_failure(step, x0, walks=walks, batch=batch, step_cap=step_cap,
                               seed=model.seed if seed is None else seed, reset=grounds.reset,
                               time_budget=time_budget, stride_budget=stride_budget,
                               progress=progress)


# --- meshed Markov chain ------------------------------------------------------------------
@dataclass(frozen=True)
class TerrainBins:
    """The terrain distribution as bins per incline level (the mesh's discrete state).

    For level ``k`` and bin ``j``: the stride ground (incline ``before`` up to ``at``,
    ``after`` beyond), its probability, and the level of the next stance foot when it
    lands beyond the break (``beyond``; otherwise the level stays ``k``). Arrays (L, M);
    bins of zero probability are padding.
    """

    before: np.ndarray
    after: np.ndarray
    at: np.ndarray
    prob: np.ndarray
    beyond: np.ndarray
    start: np.ndarray  #: (L,) distribution of the level at the first footstep

    @property
    def levels(self) -> int:
        return self.prob.shape[0]


def terrain_bins(model: st.Model, bins: int, *, reach: float = 1.2) -> TerrainBins:
    """Bins of a model: ``bins`` inclines (iid), or ``bins`` positions of the next tile
    break within ``reach`` m times the tile changes (walk; level = the tile's incline).

    The ``walk`` chain draws the distance to the next break afresh at every footstep
    from its stationary distribution (the chain forgets where in a tile the foot landed)
    and sees at most one break per stride."""
    if isinstance(model, st.IidSlopes):
        phi, p = model.bins(bins)
        one = np.ones_like(phi)[None]
        return TerrainBins(phi[None], phi[None], one, p[None], np.zeros_like(one, int),
                           np.ones(1))
    lv = model.levels
    at, pd = model.residual_bins(bins, reach)
    rows = []
    for k in range(lv.size):
        row = [(lv[k], lv[k], 1.0, pd[-1], k)]
        for j in range(bins):
            for k2, pm in model.move_probabilities(k):
                row.append((lv[k], lv[k2], at[j], pd[j] * pm, k2))
        rows.append(row)
    width = max(len(r) for r in rows)
    arr = np.zeros((lv.size, width, 5))
    for k, r in enumerate(rows):
        arr[k, : len(r)] = r
        arr[k, len(r):, 2] = 1.0
    return TerrainBins(arr[..., 0], arr[..., 1], arr[..., 2], arr[..., 3],
                       arr[..., 4].astype(int), model.stationary())


@dataclass
class Mesh:
    """The meshed chain and what it gives."""

    states: np.ndarray  #: (N, n) mesh points
    level: np.ndarray  #: (N,) incline level of each cell
    q: sp.csr_matrix  #: (N, N) transient block of the transition matrix
    fall: np.ndarray  #: (N,) probability of failing in one stride from each cell
    cell_mfpt: np.ndarray  #: (N,) MFPT from each cell (strides)
    cell_distance: np.ndarray  #: (N,) mean distance to failure from each cell (m)
    lambda2: float
    mfpt: float  #: system MFPT 1 / (1 - lambda2)
    mfpt_start: float  #: MFPT from the start state (its cell per start level)
    distance_start: float  #: mean distance to failure from the start (m)
    qsd_step: float  #: mean stride length under the quasi-stationary distribution (m)
    qsd: np.ndarray
    spacing: float
    scale: np.ndarray
    bins: int
    rounds: int
    strides: int
    capped: bool
    wall_s: float
    sim_s: float
    history: list = field(default_factory=list)  #: (round, new points, strides) per round

    @property
    def cells(self) -> int:
        return int(self.states.shape[0])

    def to_json(self) -> dict:
        return {"method": "mesh", **_finite_json({
            "mfpt": self.mfpt, "lambda2": self.lambda2, "mfpt_start": self.mfpt_start,
            "distance": self.distance_start, "qsd_step_length": self.qsd_step,
            "mfpt_distance": self.mfpt * self.qsd_step, "cells": self.cells,
            "bins": self.bins, "levels": int(self.level.max()) + 1, "spacing": self.spacing,
            "scale": [float(v) for v in self.scale], "rounds": self.rounds,
            "strides": self.strides, "capped": self.capped, "wall_s": self.wall_s,
            "sim_s": self.sim_s, "strides_per_s": self.strides / self.sim_s
            if self.sim_s > 0 else None})}


#: ``step(x, before, after, at)``: one stride from every mesh point of ``x`` (C, n) on each
#: of its bins' grounds (``before``, ``after``, ``at``: (C, M)); a :class:`StrideBatch` of
#: arrays (C, M, ...)
MeshStepFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], StrideBatch]


def _add_far(trees: dict, scaled: np.ndarray, level: np.ndarray,
             spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Greedily keep the landings farther than ``spacing`` from every mesh point of their
    level and from each other; returns (kept scaled states, their levels)."""
    keep_s, keep_l = [], []
    for lv in np.unique(level):
        cand = scaled[level == lv]
        if lv in trees:
            d, _ = trees[lv].query(cand, k=1)
            cand = cand[d > spacing]
        # greedy in landing order: a candidate is kept unless a kept one lies within spacing
        blocked = np.zeros(cand.shape[0], bool)
        tree = cKDTree(cand) if cand.shape[0] else None
        chosen = []
        for i in range(cand.shape[0]):
            if not blocked[i]:
                chosen.append(cand[i])
                blocked[tree.query_ball_point(cand[i], spacing)] = True
        keep_s += chosen
        keep_l += [lv] * len(chosen)
    n = scaled.shape[1]
    return (np.asarray(keep_s).reshape(-1, n), np.asarray(keep_l, dtype=int))


def one_stride_spread(landings: np.ndarray, prob: np.ndarray) -> np.ndarray:
    """Per-coordinate std of the landings of one stride under the terrain distribution
    (the mesh's scale; floored at 1e-3 of the largest, 1 where nothing landed)."""
    if landings.shape[0] < 2 or prob.sum() <= 0:
        return np.ones(landings.shape[1])
    w = prob / prob.sum()
    mean = w @ landings
    spread = np.sqrt(w @ (landings - mean) ** 2)
    return np.maximum(spread, 1e-3 * max(float(spread.max()), 1e-12))


@dataclass
class Grown:
    """A grown mesh before its chain: the points, and every point's landing per bin."""

    pts: np.ndarray  #: (N, n) mesh points
    lvl: np.ndarray  #: (N,) their incline levels
    x: np.ndarray  #: (N, M, n) landing of each (point, bin); NaN where the stride failed
    ok: np.ndarray  #: (N, M) the stride succeeded (and the bin is not padding)
    lv: np.ndarray  #: (N, M) level of the landing
    dx: np.ndarray  #: (N, M) stance-foot advance
    scale: np.ndarray
    rounds: int
    history: list
    capped: bool
    sim_s: float


def grow_points(step: MeshStepFn, starts: np.ndarray, bins: TerrainBins, *, spacing: float,
                scale: np.ndarray | None, max_cells: int, max_rounds: int,
                progress: bool, adds: np.ndarray | None = None) -> Grown:
    """The rounds of :func:`grow_mesh` from every row of ``starts`` (S, n) at every level;
    ``adds`` (M,): the bin columns whose landings may become points (default all)."""
    from tqdm import tqdm

    sim_s = 0.0
    n_lv, m = bins.prob.shape
    pts = np.tile(starts, (n_lv, 1))
    lvl = np.repeat(np.arange(n_lv), starts.shape[0])
    land_x = np.zeros((0, m, pts.shape[1]))
    land_ok = np.zeros((0, m), bool)
    land_lv = np.zeros((0, m), int)
    land_dx = np.zeros((0, m))
    done = 0
    history = []
    capped = False
    trees: dict = {}
    rounds = 0
    with tqdm(desc="mfpt mesh", unit="cell", file=sys.stderr, disable=not progress) as bar:
        while done < pts.shape[0]:
            rounds += 1
            new = np.arange(done, pts.shape[0])
            lv_new = lvl[new]
            ts = time.perf_counter()
            res = step(pts[new], bins.before[lv_new], bins.after[lv_new], bins.at[lv_new])
            sim_s += time.perf_counter() - ts
            # (point, bin) pairs, point-major; bins of zero probability (padding) are dropped
            live = (bins.prob[lv_new] > 0).ravel()
            lv = np.repeat(lv_new, m)
            pairs_j = np.tile(np.arange(m), new.size)
            ok = res.ok.ravel() & live
            xs = np.where(ok[:, None], res.x.reshape(ok.size, -1), np.nan)
            dx = np.where(ok, res.dx.ravel(), 0.0)
            beyond = bins.beyond[lv, pairs_j]
            nxt = np.where(dx > bins.at[lv, pairs_j], beyond, lv)
            land_x = np.concatenate([land_x, xs.reshape(new.size, m, -1)])
            land_ok = np.concatenate([land_ok, ok.reshape(new.size, m)])
            land_lv = np.concatenate([land_lv, nxt.reshape(new.size, m)])
            land_dx = np.concatenate([land_dx, dx.reshape(new.size, m)])
            done = pts.shape[0]
            if scale is None:  # one level's spread (levels apart differ by their inclines)
                one = ok & (lv == int(np.argmax(bins.start)))
                scale = one_stride_spread(xs[one], bins.prob[lv, pairs_j][one])
            grows = ok if adds is None else ok & np.tile(adds, new.size)
            scaled = xs[grows] / scale
            trees = {k: cKDTree(pts[lvl == k] / scale) for k in np.unique(lvl)}
            add_s, add_l = _add_far(trees, scaled, nxt[grows], spacing)
            room = max_cells - pts.shape[0]
            if add_s.shape[0] > room:
                capped = True
                add_s, add_l = add_s[:room], add_l[:room]
            pts = np.concatenate([pts, add_s * scale])
            lvl = np.concatenate([lvl, add_l])
            history.append((rounds, int(add_s.shape[0]), int(live.sum())))
            bar.update(new.size)
            bar.set_postfix(cells=pts.shape[0])
            if rounds >= max_rounds and done < pts.shape[0]:
                capped = True
                break
    # drop the points never expanded (capped runs): their landings go to the nearest kept
    return Grown(pts[:done], lvl[:done], land_x, land_ok, land_lv, land_dx,
                 np.asarray(scale), rounds, history, capped, sim_s)


def transitions(g: Grown, prob: np.ndarray, cols: slice = slice(None)
                ) -> tuple[sp.csr_matrix, np.ndarray]:
    """The chain of a grown mesh over the bin columns ``cols`` (bin probabilities ``prob``
    (L, M) per level): each landing goes to the nearest mesh point of its level. Returns
    the transient block Q (N, N) and the mean advance per stride from each cell."""
    n = g.pts.shape[0]
    x, ok, lv, dx = g.x[:, cols], g.ok[:, cols], g.lv[:, cols], g.dx[:, cols]
    m = ok.shape[1]
    trees = {k: cKDTree(g.pts[g.lvl == k] / g.scale) for k in np.unique(g.lvl)}
    index_of = {k: np.nonzero(g.lvl == k)[0] for k in np.unique(g.lvl)}
    p = prob[g.lvl]
    rows_all = np.repeat(np.arange(n), m).reshape(n, m)
    target = np.zeros((n, m), dtype=int)
    for k, tree in trees.items():
        sel = ok & (lv == k)
        if sel.any():
            target[sel] = index_of[k][tree.query(x[sel] / g.scale, k=1)[1]]
    q = sp.csr_matrix((p[ok], (rows_all[ok], target[ok])), shape=(n, n))
    return q, np.sum(p * np.where(ok, dx, 0.0), axis=1)


def grow_mesh(step: MeshStepFn, x0: np.ndarray, bins: TerrainBins, *, spacing: float,
              scale: np.ndarray | None = None, max_cells: int = 20_000,
              max_rounds: int = 200, progress: bool = False) -> Mesh:
    """Saglam & Byl's mesh for any batched stride ``step(x, before, after, at)``.

    Starts from ``x0`` at every incline level; each round strides from every new point
    for every bin of its level and adds the far landings (scaled by ``scale``, default
    the one-stride spread from ``x0`` on the most likely start level,
    :func:`one_stride_spread`) until a round adds
    none (or ``max_cells`` / ``max_rounds`` is reached: ``capped``). Then builds and
    solves the chain, each landing going to the nearest mesh point of its level.
    (Snapping a landing to its cell adds a rounding error of up to ``spacing`` to every
    stride, i.e. extra noise: the mesh MFPT is biased low when the spacing is not small
    against the one-stride spread.)
    """
    t0 = time.perf_counter()
    g = grow_points(step, np.asarray(x0, float)[None], bins, spacing=spacing, scale=scale,
                    max_cells=max_cells, max_rounds=max_rounds, progress=progress)
    q, step_len = transitions(g, bins.prob)
    n_lv, m = bins.prob.shape
    fall = 1.0 - np.asarray(q.sum(axis=1)).ravel()
    cell_mfpt = markov.first_passage(q)
    cell_dist = markov.first_passage(q, step_len)
    meta = markov.metastable(q)
    start = bins.start
    mfpt_start = float(np.dot(start, cell_mfpt[:n_lv]))
    dist_start = float(np.dot(start, cell_dist[:n_lv]))
    qsd_step = float(np.dot(meta.distribution, step_len / np.maximum(1.0 - fall, 1e-300)))
    return Mesh(g.pts, g.lvl, q, fall, cell_mfpt, cell_dist, meta.lambda2, meta.mfpt,
                mfpt_start, dist_start, qsd_step, meta.distribution, spacing, g.scale, m,
                g.rounds, int(sum(h[2] for h in g.history)), g.capped,
                time.perf_counter() - t0, g.sim_s, g.history)


def mesh(strides: Strides, x0: Any, model: st.Model, *, bins: int = 20,
         spacing: float = 1.0, scale: np.ndarray | None = None, max_cells: int = 20_000,
         progress: bool = False) -> Mesh:
    """Meshed-chain MFPT of a controller on ``model`` from post-impact state ``x0``."""
    return grow_mesh(mesh_step(strides), np.asarray(x0, float), terrain_bins(model, bins),
                     spacing=spacing, scale=scale, max_cells=max_cells, progress=progress)


def mesh_step(strides: Strides) -> MeshStepFn:
    """A controller's stride map over mesh points and their bins' grounds (one integrated
    flow per point, :meth:`Strides.on_grounds`)."""
    def step(x, before, after, at):
        return strides.on_grounds(x, st.stride_ground(before, after, after, at, at + 1.0))
    return step


def convergence(strides: Strides, x0: Any, model: st.Model, *, bins: int = 20,
                spacing: float = 1.0, max_cells: int = 20_000,
                progress: bool = False) -> list[dict]:
    """The mesh MFPT at (spacing, bins), each halved/doubled and both: one row each
    (the scale of the base mesh is kept), with the changes of the system MFPT
    (``change``) and of the MFPT from the start (``change_start``) relative to the base."""
    base_mesh = mesh(strides, x0, model, bins=bins, spacing=spacing, max_cells=max_cells,
                     progress=progress)
    rows = [("base", base_mesh)]
    for name, sp_, b in (("spacing/2", spacing / 2, bins), ("bins*2", spacing, 2 * bins),
                         ("both", spacing / 2, 2 * bins)):
        rows.append((name, mesh(strides, x0, model, bins=b, spacing=sp_,
                                scale=base_mesh.scale, max_cells=max_cells, progress=progress)))

    def change(new: float, old: float) -> float:
        return (new - old) / old if math.isfinite(old) and old > 0 else math.nan

    return [_finite_json({"refinement": name, "spacing": msh.spacing, "bins": msh.bins,
                          "cells": msh.cells, "mfpt": msh.mfpt, "lambda2": msh.lambda2,
                          "mfpt_start": msh.mfpt_start,
                          "change": change(msh.mfpt, base_mesh.mfpt),
                          "change_start": change(msh.mfpt_start, base_mesh.mfpt_start),
                          "wall_s": msh.wall_s, "capped": msh.capped})
            for name, msh in rows]


# --- tables for the experiments -------------------------------------------------------------
def start_incline(model: st.Model) -> float:
    """The incline a controller's start state is settled on: the mean of ``model``."""
    if isinstance(model, st.IidSlopes):
        return float(model.mean)
    return 0.5 * (model.lo + model.hi)


def start_rule(model: st.Model, method: str) -> str:
    """Where :func:`estimate`'s walks start: ``"level-steady"`` (Monte Carlo on the ``walk``
    terrain: each walk from the controller's steady state on its first tile's incline,
    :func:`settled_levels`) or ``"mean"`` (every walk, or the mesh, from the state settled
    on the model's mean incline)."""
    return ("level-steady" if method == "montecarlo" and isinstance(model, st.InclineWalk)
            else "mean")


def estimate(strides: Strides, x0: Any, model: st.Model, *, method: str = "mesh",
             bins: int = 20, spacing: float = 1.0, max_cells: int = 20_000,
             walks: int = 4096, step_cap: int = 10_000, time_budget: float | None = None,
             stride_budget: int | None = None, batch: int = 512, seed: int | None = None,
             progress: bool = False, start: tuple[np.ndarray, bool] | None = None) -> dict:
    """One controller's MFPT on ``model`` by ``method`` (``mesh`` or ``montecarlo``),
    from its state settled on the model's mean incline (``settled``: False when a stride
    of the settling failed and the walks start from ``x0`` itself); a JSON-able dict.
    ``start``: that settling's result, :func:`settled` ``(strides, x0, start_incline(model))``,
    where the caller has it already (several models with one mean).

    The Monte Carlo walks on the ``walk`` terrain start from the level of their first
    tile, stationary-distributed, so each starts from the controller's steady state on
    that level (``start`` ``"level-steady"``, :func:`start_rule`; ``levels_settled``: on how
    many levels it has one): from the middle level's state, most walks would begin with a
    jump of several levels that no walk on the terrain meets."""
    x, ok = settled(strides, x0, start_incline(model)) if start is None else start
    t0 = time.perf_counter()
    rule, extra = start_rule(model, method), {}
    if method == "mesh":
        out = mesh(strides, x, model, bins=bins, spacing=spacing, max_cells=max_cells,
                   progress=progress).to_json()
    elif method == "montecarlo":
        level_starts = None
        if rule == "level-steady":
            level_starts, level_ok = settled_levels(strides, x, model.levels)
            extra = {"levels_settled": int(level_ok.sum()), "levels": int(level_ok.size)}
        out = monte_carlo(strides, x, model, walks=walks, step_cap=step_cap, batch=batch,
                          seed=seed, time_budget=time_budget, stride_budget=stride_budget,
                          progress=progress, level_starts=level_starts).to_json()
    else:
        raise ValueError(f"unknown MFPT method {method!r} (use 'mesh' or 'montecarlo')")
    return {**out, "start_state": [float(v) for v in x], "settled": ok, "start": rule,
            **extra, "total_s": time.perf_counter() - t0}
