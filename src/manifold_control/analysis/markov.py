"""Absorbing Markov chains and failure-rate intervals: the algebra of the MFPT.

A walker on stochastic terrain, observed at its post-impact states, is a Markov chain
with one absorbing state F (fallen). With the transient block ``Q`` (cells to cells) of
the transition matrix ``T = [[Q, r], [0, 1]]`` (Byl & Tedrake, "Metastable walking
machines", IJRR 2009, Sec. 4; Saglam & Byl, "Meshing hybrid zero dynamics for rough
terrain walking", ICRA 2015):

* the mean first passage time (strides until absorption, the falling stride included)
  from every cell is ``m = (I - Q)^{-1} 1``; a per-stride value ``v`` in place of ``1``
  gives the mean first passage value (distance, time) (:func:`first_passage`);
* the Perron root ``lambda_2`` of ``Q`` (T's second eigenvalue, ``lambda_1 = 1`` being F's)
  with its left eigenvector, the quasi-stationary ("metastable") distribution, gives the
  system MFPT ``1 / (1 - lambda_2)`` (:func:`metastable`).

For Monte Carlo, :func:`failure_interval` is the exact (Garwood) Poisson interval of a
per-stride failure rate from ``falls`` failures in ``steps`` strides.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy import stats

#: below this many cells the eigenproblem is solved densely (ARPACK needs k < n - 1)
_DENSE_CELLS = 64


def first_passage(q: sp.spmatrix, value: np.ndarray | None = None) -> np.ndarray:
    """Mean first passage value from every cell: solves ``(I - Q) m = v`` (``v = 1``: the
    MFPT in strides). Cells from which F is never reached get ``inf``.

    The solve is iterative (BiCGSTAB to a relative residual of 1e-12): a mesh's chain
    connects each cell to its neighbours in a 3-4 dimensional state space, and a direct
    sparse factorization fills in (15,440 cells: 7.1 s against 0.9 s iterative, the
    same MFPT to 1e-13; 64,789 cells: most of a half-hour mesh). A direct solve is the
    fallback if the iteration does not converge."""
    q = sp.csr_matrix(q)
    n = q.shape[0]
    v = np.ones(n) if value is None else np.asarray(value, dtype=float)
    # cells that reach F: backward reachability from the cells with r > 0
    r = 1.0 - np.asarray(q.sum(axis=1)).ravel()
    leaks = r > 1e-15
    reach = leaks.copy()
    qt = sp.csr_matrix(q.T)
    frontier = np.nonzero(leaks)[0]
    while frontier.size:
        nxt = np.unique(qt[frontier].indices)
        nxt = nxt[~reach[nxt]]
        reach[nxt] = True
        frontier = nxt
    out = np.full(n, math.inf)
    idx = np.nonzero(reach)[0]
    if idx.size:
        a = sp.identity(idx.size, format="csr") - q[idx][:, idx]
        b = v[idx]
        m, info = spla.bicgstab(a, b, rtol=1e-12, atol=0.0, maxiter=max(1000, 10 * idx.size))
        scale = max(float(np.abs(b).max()), 1e-300)
        if info != 0 or not np.all(np.isfinite(m)) or np.abs(a @ m - b).max() > 1e-9 * scale:
            m = spla.spsolve(a.tocsc(), b)
        out[idx] = m
    return out


@dataclass(frozen=True)
class Metastable:
    """Perron root of Q, the system MFPT and the quasi-stationary distribution."""

    lambda2: float
    mfpt: float  #: 1 / (1 - lambda2) (inf when lambda2 = 1)
    distribution: np.ndarray  #: (n,) quasi-stationary distribution, sums to 1


def metastable(q: sp.spmatrix) -> Metastable:
    """``lambda_2`` (the Perron root of Q) and its left eigenvector, normalized to sum 1."""
    q = sp.csr_matrix(q)
    n = q.shape[0]
    if n <= _DENSE_CELLS:
        w, vl = np.linalg.eig(q.toarray().T)
    else:
        w, vl = spla.eigs(q.T.tocsc(), k=1, which="LM", tol=1e-13, maxiter=20 * n + 1000)
    k = int(np.argmax(w.real))
    lam = float(w[k].real)
    pi = np.abs(vl[:, k].real)
    pi = pi / pi.sum()
    lam = min(lam, 1.0)
    return Metastable(lam, math.inf if lam >= 1.0 else 1.0 / (1.0 - lam), pi)


def failure_interval(falls: int, steps: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact Poisson (Garwood) interval of the per-stride failure rate ``falls / steps``:
    ``[chi2(a/2; 2F) / 2S, chi2(1 - a/2; 2F + 2) / 2S]`` with ``a = 1 - confidence``."""
    if steps <= 0:
        return 0.0, math.inf
    a = 1.0 - confidence
    lo = 0.0 if falls == 0 else float(stats.chi2.ppf(a / 2, 2 * falls)) / (2 * steps)
    hi = float(stats.chi2.ppf(1 - a / 2, 2 * falls + 2)) / (2 * steps)
    return lo, hi


def mfpt_interval(falls: int, steps: int, confidence: float = 0.95) -> tuple[float, float, float]:
    """(MFPT estimate ``steps / falls``, its lower and upper bound) from
    :func:`failure_interval` (``inf`` where no fall was seen)."""
    lo, hi = failure_interval(falls, steps, confidence)
    est = math.inf if falls == 0 else steps / falls
    return est, (1.0 / hi if hi > 0 else math.inf), (1.0 / lo if lo > 0 else math.inf)
