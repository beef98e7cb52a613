"""Stability margins on slopes: the paper's 10 s test (Sec. IV-B, Fig. 4).

"This was tested by setting a test incline, and allowing the system to run for 10
seconds. If no collapse happened by this time, the test incline was raised (lowered),
until an incline was found for which the system can no longer maintain stability."

Here the stepping is done as one batched run over a grid of test inclines (every
incline of the grid walks at once, with ``vmap`` over terrains); the contiguous run of
successes around the training incline is then refined by batched bisection rounds at
each end. Every walk starts from the same state ``x0`` (the controller's post-impact
state on its own cycle) with the stance foot at the origin of the test slope.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import jax.numpy as jnp
import numpy as np

from manifold_control import simulate, terrain
from manifold_control.walkers import base

#: the paper's test duration (s)
TEST_SECONDS = 10.0


@dataclass(frozen=True)
class Margins:
    """Lowest and highest incline (rad) on which the controller walks for the test time.

    ``lower``/``upper`` are the last inclines that passed; ``lower_fail``/``upper_fail``
    the first that failed beyond them (``None`` where the search span ended first).
    Both are ``None`` when the walker fails even on ``center``.
    """

    center: float
    lower: float | None
    upper: float | None
    lower_fail: float | None
    upper_fail: float | None
    walks: int
    lower_outcome: str | None = None
    upper_outcome: str | None = None

    def to_json(self) -> dict:
        return {"center": self.center, "lower": self.lower, "upper": self.upper,
                "lower_fail": self.lower_fail, "upper_fail": self.upper_fail,
                "lower_outcome": self.lower_outcome, "upper_outcome": self.upper_outcome,
                "walks": self.walks, "seconds": TEST_SECONDS}


def walk_inclines(walker: base.Walker, policy: simulate.Policy, params: Any, x0: Any,
                  inclines: np.ndarray, *, seconds: float = TEST_SECONDS,
                  options: simulate.SimOptions = simulate.SimOptions()) -> np.ndarray:
    """Outcome codes (K,) of walking ``seconds`` from x0 on each constant slope.

    The batch is padded to a power of two, at least four (:func:`simulate.padded_lanes`;
    repeating the last incline), so the margin
    searches of many controllers, whose grids differ in length, share a few compiled
    programs: a compass ring's 10 s batch compiles in ~20 s and runs in ~0.15 s. The
    padding's walks are not counted as simulated time.
    """
    inclines = np.asarray(inclines, dtype=float)
    count = inclines.size
    inclines = np.concatenate(
        [inclines, np.full(simulate.padded_lanes(count) - count, inclines[-1])])
    grounds = terrain.Terrain(jnp.tile(jnp.array([0.0, 1.0]), (inclines.size, 1)),
                              jnp.stack([jnp.zeros(inclines.size), jnp.tan(inclines)], axis=1))
    x0s = jnp.broadcast_to(jnp.asarray(x0, jnp.float64), (inclines.size, walker.n_state))
    res = simulate.rollout_batch(walker, policy, params, x0s, ground=grounds, seconds=seconds,
                                 options=dataclasses.replace(options, early_exit=True),
                                 batch_ground=True, lanes=count)
    return np.asarray(res.outcome)[:count]


def _refine(walker, policy, params, x0, ends, rounds, points, seconds, options):
    """Batched bisection between passing and failing inclines, every end at once.

    ``ends``: ``[(passing, failing), ...]``; each round walks ``points`` inclines between
    each end's pair in one batch (both ends of a margin share the batch, and so its
    compiled program with the grid's where the sizes round to the same power of two).
    Returns ``[(passing, failing, failing outcome code or None), ...]`` and the walks."""
    ends = [(ok, bad, None) for ok, bad in ends]
    walks = 0
    for _ in range(rounds if ends else 0):
        grids = [np.linspace(ok, bad, points + 2)[1:-1] for ok, bad, _ in ends]
        codes = walk_inclines(walker, policy, params, x0, np.concatenate(grids),
                              seconds=seconds, options=options)
        walks += codes.size
        for i, grid in enumerate(grids):
            ok_phi, bad_phi, bad_code = ends[i]
            mine = codes[i * points:(i + 1) * points]
            fails = np.nonzero(mine != base.RUNNING)[0]
            if fails.size == 0:
                ok_phi = grid[-1]
            else:
                k = fails[0]
                bad_phi, bad_code = grid[k], int(mine[k])
                if k > 0:
                    ok_phi = grid[k - 1]
            ends[i] = (ok_phi, bad_phi, bad_code)
    return ends, walks


def margins(walker: base.Walker, policy: simulate.Policy, params: Any, x0: Any, *,
            center: float, span: tuple[float, float] = (-0.3, 0.3), step: float = 0.01,
            refine_rounds: int = 2, refine_points: int = 7, seconds: float = TEST_SECONDS,
            options: simulate.SimOptions = simulate.SimOptions()) -> Margins:
    """The paper's stability margins around the training incline ``center``.

    A grid of inclines ``center + k * step`` within ``span`` is walked at once; the run of
    successes containing ``center`` is found and each of its ends refined by
    ``refine_rounds`` batched rounds of ``refine_points`` inclines, both ends in one batch
    (final resolution ``step / (refine_points + 1) ** refine_rounds``).
    """
    n_lo = int(np.floor((center - span[0]) / step + 1e-9))
    n_hi = int(np.floor((span[1] - center) / step + 1e-9))
    grid = center + step * np.arange(-n_lo, n_hi + 1)
    codes = walk_inclines(walker, policy, params, x0, grid, seconds=seconds, options=options)
    walks = grid.size
    ok = codes == base.RUNNING
    c = n_lo
    if not ok[c]:
        return Margins(center, None, None, None, None, walks,
                       base.OUTCOME_NAMES[int(codes[c])], base.OUTCOME_NAMES[int(codes[c])])
    lo = c
    while lo > 0 and ok[lo - 1]:
        lo -= 1
    hi = c
    while hi < grid.size - 1 and ok[hi + 1]:
        hi += 1
    sides = (("lower", lo, lo - 1), ("upper", hi, hi + 1))
    inside = [(side, idx, nxt) for side, idx, nxt in sides if 0 <= nxt < grid.size]
    refined, w = _refine(walker, policy, params, x0,
                         [(grid[idx], grid[nxt]) for _, idx, nxt in inside],
                         refine_rounds, refine_points, seconds, options)
    walks += w
    result = {side: (float(grid[idx]), None, None) for side, idx, _ in sides}
    for (side, _, nxt), (good, bad, code) in zip(inside, refined, strict=True):
        code = int(codes[nxt]) if code is None else code
        result[side] = (float(good), float(bad), base.OUTCOME_NAMES[code])
    return Margins(center, result["lower"][0], result["upper"][0], result["lower"][1],
                   result["upper"][1], walks, result["lower"][2], result["upper"][2])
