"""Switching among controllers by their meshed chains (beyond the paper).

Manifold control mixes its rings into one composite by eq. 3's normalized sum. Saglam &
Byl ("Meshing hybrid zero dynamics for rough terrain walking", ICRA 2015; "Switching
policies for metastable walking", CDC 2013) instead *switch*: at every heel strike one
controller of a set is chosen from the post-impact state, the one that maximizes the
mean first passage time (MFPT) on the meshed Markov chain of the terrain distribution.

* :func:`grow` meshes the post-impact states reached from every controller's start
  under *any* of the controllers (one mesh for all of them,
  :func:`manifold_control.analysis.mfpt.grow_mesh` with the controllers' strides side by
  side) and gives each controller's transient block ``Q_k`` on it.
* :func:`best_switching` solves ``m(c) = 1 + max_k (Q_k m)(c)`` by policy iteration
  (Howard's): evaluate the chosen rows' chain with
  :func:`manifold_control.analysis.markov.first_passage`, then choose in every cell the
  controller whose one-stride backup is largest, until no cell changes.
* :class:`Switched` is the switching controller as a stride function of the Monte Carlo
  estimator: each row strides under the choice of the mesh cell nearest its state. By
  default the lookup ignores the incline level, which the ``walk`` mesh carries in its
  cells but a blind walker does not see; the sighted variant reads it from the ground.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from manifold_control.analysis import markov
from manifold_control.analysis import mfpt as mfpt_mod

#: MFPT that stands for "never fails" in the backups (cells whose chain never reaches F)
_NEVER = 1e12


@dataclass
class SwitchingMesh:
    """One mesh for several controllers, and each controller's chain on it."""

    states: np.ndarray  #: (N, n) mesh points
    level: np.ndarray  #: (N,) incline level of each cell
    scale: np.ndarray  #: the state scaling of the mesh's spacing
    qs: list[sp.csr_matrix]  #: (N, N) transient block of each controller
    starts: int  #: the first ``starts * levels`` cells are the starts at every level
    strides: int
    capped: bool


@dataclass
class Switching:
    """The best switching policy on a mesh."""

    choice: np.ndarray  #: (N,) controller chosen in each cell
    cell_mfpt: np.ndarray  #: (N,) MFPT from each cell under the policy (strides)
    own_mfpt: np.ndarray  #: (K, N) MFPT from each cell of each controller alone
    iterations: int


def _rows(qs: Sequence[sp.spmatrix], choice: np.ndarray) -> sp.csr_matrix:
    """The chain that takes row ``c`` of ``qs[choice[c]]``."""
    return sp.csr_matrix(sum(sp.diags((choice == k).astype(float)) @ q
                             for k, q in enumerate(qs)))


def best_switching(qs: Sequence[sp.spmatrix], *, initial: np.ndarray | None = None,
                   max_iterations: int = 100) -> Switching:
    """Policy iteration for the switching policy of largest MFPT from every cell.

    Starts from ``initial`` (N,), by default the controller that alone has the largest
    MFPT from each cell; ``max_iterations = 1`` is one policy improvement of
    ``initial``. A cell
    changes controller only where another's backup ``1 + Q_k m`` exceeds the present by
    more than a relative 1e-9 (so round-off cannot make it cycle). Each step can only
    raise ``m`` (policy improvement), and a finite chain has finitely many policies."""
    qs = [sp.csr_matrix(q) for q in qs]
    own = np.stack([markov.first_passage(q) for q in qs])
    choice = np.argmax(own, axis=0) if initial is None else np.asarray(initial, int).copy()
    cells = np.arange(choice.size)
    for it in range(1, max_iterations + 1):
        m = markov.first_passage(_rows(qs, choice))
        capped = np.minimum(m, _NEVER)
        backup = np.stack([1.0 + q @ capped for q in qs])
        better = backup.max(axis=0) > backup[choice, cells] * (1 + 1e-9)
        if not better.any():
            return Switching(choice, m, own, it)
        choice = np.where(better, backup.argmax(axis=0), choice)
    return Switching(choice, markov.first_passage(_rows(qs, choice)), own, max_iterations)


def grow(steps: Sequence[mfpt_mod.MeshStepFn], starts: np.ndarray, bins: mfpt_mod.TerrainBins,
         *, spacing: float, scale: np.ndarray | None = None, max_cells: int = 20_000,
         max_rounds: int = 200, progress: bool = False,
         grow_with: Sequence[int] | None = None) -> SwitchingMesh:
    """One mesh of the states that controllers ``steps`` reach from ``starts`` (S, n),
    each start at every level: every new point strides under every controller on every
    bin of its level, and the far landings of all of them become points
    (:func:`manifold_control.analysis.mfpt.grow_mesh`'s rule). The default ``scale`` is
    the median over the (growing) controllers of each one's one-stride spread from its own
    start (row ``k`` of ``starts`` for controller ``k``, where there is one per controller; else the
    first) on the most likely start level: the spread of all of them together would
    measure how far apart their cycles lie, not one stride's noise.

    ``grow_with``: only these controllers' landings become points (default all); the
    others' landings go to their nearest point, as a capped mesh's do. With one
    controller the mesh is that controller's own (:func:`mfpt.grow_mesh`), and the others
    are judged on the states it visits."""
    k, m = len(steps), bins.prob.shape[1]
    starts = np.asarray(starts, float)
    if scale is None:
        scale = _median_spread(steps, starts, bins,
                               range(k) if grow_with is None else grow_with)
    side = dataclasses.replace(bins, **{f: np.tile(getattr(bins, f), (1, k)) for f in
                                        ("before", "after", "at", "beyond")},
                               prob=np.tile(bins.prob, (1, k)) / k)

    cut = [slice(i * m, (i + 1) * m) for i in range(k)]  # controller i's bin columns

    def step(x, before, after, at):
        parts = [dataclasses.astuple(s(x, before[:, c], after[:, c], at[:, c]))
                 for s, c in zip(steps, cut, strict=True)]
        return mfpt_mod.StrideBatch(*(np.concatenate(a, axis=1)
                                      for a in zip(*parts, strict=True)))

    adds = None if grow_with is None else np.repeat(np.isin(np.arange(k), grow_with), m)
    g = mfpt_mod.grow_points(step, starts, side, spacing=spacing,
                             scale=scale, max_cells=max_cells, max_rounds=max_rounds,
                             progress=progress, adds=adds)
    qs = [mfpt_mod.transitions(g, bins.prob, c)[0] for c in cut]
    return SwitchingMesh(g.pts, g.lvl, g.scale, qs, int(starts.shape[0]),
                         int(sum(h[2] for h in g.history)), g.capped)


def _median_spread(steps: Sequence[mfpt_mod.MeshStepFn], starts: np.ndarray,
                   bins: mfpt_mod.TerrainBins, which: Sequence[int]) -> np.ndarray:
    """Per coordinate, the median over controllers ``which`` of one stride's spread from
    its start."""
    lv = int(np.argmax(bins.start))
    spreads = []
    for i in which:
        s = steps[i]
        x = starts[min(i, starts.shape[0] - 1)][None]
        res = s(x, bins.before[lv][None], bins.after[lv][None], bins.at[lv][None])
        ok = res.ok[0] & (bins.prob[lv] > 0)
        spreads.append(mfpt_mod.one_stride_spread(res.x[0][ok], bins.prob[lv][ok]))
    return np.median(np.stack(spreads), axis=0)


@dataclass(frozen=True)
class Switched:
    """The switching controller as a stride function (``strides(x, ground)``, as
    :class:`~manifold_control.analysis.mfpt.Strides`): each row strides under
    ``strides[choice[c]]``, ``c`` the mesh cell nearest its post-impact state in the
    mesh's scaled coordinates.

    Blind by default: the nearest cell of any incline level. With ``inclines`` (the
    levels' inclines) and ``level`` (each cell's), the *sighted* variant looks only among
    the cells of the level under the stance foot, read from the stride's ground: the
    chain's own policy, and an upper bound for a blind one, not the paper's setting."""

    strides: tuple[Any, ...]
    cells: np.ndarray  #: (N, n) mesh points
    choice: np.ndarray  #: (N,) controller of each cell
    scale: np.ndarray
    inclines: np.ndarray | None = None  #: (L,) sighted: the inclines of the levels
    level: np.ndarray | None = None  #: (N,) sighted: each cell's level

    def __post_init__(self) -> None:
        scaled = self.cells / self.scale
        if self.inclines is None:
            trees = {None: (cKDTree(scaled), np.arange(len(scaled)))}
        else:
            trees = {k: (cKDTree(scaled[self.level == k]), np.nonzero(self.level == k)[0])
                     for k in np.unique(self.level)}
        object.__setattr__(self, "_trees", trees)

    def pick(self, x: np.ndarray, incline: np.ndarray | None = None) -> np.ndarray:
        """The controller chosen for every row of ``x`` (B, n); sighted: on ``incline``."""
        scaled = np.nan_to_num(np.asarray(x) / self.scale)
        if self.inclines is None:
            tree, index = self._trees[None]
            return self.choice[index[tree.query(scaled, k=1)[1]]]
        lv = np.abs(np.asarray(incline)[:, None] - self.inclines[None]).argmin(axis=1)
        out = np.empty(len(scaled), dtype=self.choice.dtype)
        for k in np.unique(lv):
            rows = lv == k
            # a level without cells borrows the nearest level's
            tree, index = self._trees[min(self._trees, key=lambda j, k=k: abs(j - k))]
            out[rows] = self.choice[index[tree.query(scaled[rows], k=1)[1]]]
        return out

    def __call__(self, x: np.ndarray, ground: Any) -> mfpt_mod.StrideBatch:
        x = np.asarray(x, dtype=float)
        ground = tuple(np.asarray(g, dtype=float) for g in ground)
        # the incline under the stance foot: the ground's first segment (stride_ground)
        pick = self.pick(x, None if self.inclines is None else np.arctan(-ground[1][:, 0]))
        out = None
        for k in np.unique(pick):
            rows = np.nonzero(pick == k)[0]
            res = dataclasses.astuple(self.strides[k](x[rows], tuple(g[rows] for g in ground)))
            if out is None:
                out = [np.empty((x.shape[0],) + a.shape[1:], a.dtype) for a in res]
            for o, a in zip(out, res, strict=True):
                o[rows] = a
        return mfpt_mod.StrideBatch(*out)
