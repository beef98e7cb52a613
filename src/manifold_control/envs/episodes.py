"""Episodes of one walker stepped together: the physics and bookkeeping of the
environments (:class:`~manifold_control.envs.walker_env.WalkerEnv` is one episode,
:class:`~manifold_control.envs.vector.WalkerVectorEnv` many).

Every step of every episode runs one compiled, batched rollout piece
(:func:`manifold_control.simulate.piece_function`): the actions held for one control
period, the heel strikes located inside their RK4 steps, each episode on its own
terrain. The rest (clocks, heel-strike counts, outcomes, rewards, the end of an
episode) is NumPy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from manifold_control import simulate, walkers
from manifold_control import terrain as terrain_mod
from manifold_control.envs import specs

#: outcomes that end an episode (terminated)
FAILURES = ("fall", "backwards", "diverged", "no_impact")
#: outcome names by code
_OUTCOMES = np.array(walkers.base.OUTCOME_NAMES, dtype=object)


@dataclass(frozen=True)
class HeldAction:
    """The policy ``u = params``: the action held over a control period."""

    n_control: int

    def __call__(self, params: Any, x: Any) -> Any:
        return jnp.asarray(params, dtype=x.dtype)


def draw_terrain(spec: specs.EnvSpec, rng: np.random.Generator) -> terrain_mod.TileTerrain:
    """A rough terrain of the walker's experiment kind, its seed drawn from ``rng``."""
    return terrain_mod.rough(int(rng.integers(2**31)), **spec.terrain)


class Episodes:
    """``n`` episodes of walker ``model`` (see the environments for the arguments)."""

    def __init__(self, model: str, n: int, *, control_period: float, dt: float,
                 time_limit: float, fall_penalty: float, observe_incline: bool):
        self.spec = specs.get(model)
        self.walker = walkers.get(model)
        steps = round(control_period / dt)
        if steps < 1 or not math.isclose(steps * dt, control_period, rel_tol=1e-9):
            raise ValueError(f"control_period {control_period} s is not a whole number of "
                             f"dt = {dt} s steps")
        self.n, self.control_period, self.dt = n, control_period, dt
        self.time_limit, self.fall_penalty = time_limit, fall_penalty
        self.observe_incline = observe_incline
        self.options = simulate.SimOptions(dt=dt, max_impacts=4)
        self.piece = simulate.piece_function(
            self.walker, HeldAction(self.walker.n_control), seconds=control_period,
            options=self.options, reward=self.spec.reward, batched=True)
        self.start_state = self.spec.start_state()
        self.limit = self.spec.torque_limit
        self.n_obs = self.walker.n_state + int(observe_incline)
        ns = self.walker.n_state
        self.x = np.zeros((n, ns))
        self.foot = np.zeros((n, 2))
        self.t, self.t_last = np.zeros(n), np.zeros(n)
        self.steps = np.zeros(n, dtype=np.int64)
        self.outcome = np.full(n, "running", dtype=object)
        self.grounds: list[terrain_mod.TileTerrain | None] = [None] * n
        # per episode, from its terrain (:meth:`index_grounds`): where it starts and ends,
        # and its tiles' far edges and inclines
        self._start_x, self._end_x = np.zeros(n), np.zeros(n)
        self._edges: list[np.ndarray] = [np.zeros(0)] * n
        self._inclines: list[np.ndarray] = [np.zeros(0)] * n
        self._xs = self._ys = None  # (n, K) padded breakpoints of every episode's terrain
        self._device_ground = None

    def index_grounds(self) -> None:
        """Read every episode's terrain of :attr:`grounds` (:meth:`_index`)."""
        for i in range(self.n):
            self._index(i)

    def _index(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Read episode ``i``'s terrain once, instead of at every step: where it starts
        and ends, its tiles' far edges and inclines; returns its breakpoints."""
        ground = self.grounds[i]
        xs, ys = ground.breakpoints()  # run-up start, tile 0's near edge, the far edges
        self._start_x[i], self._end_x[i] = ground.start_x, ground.end_x
        self._edges[i] = xs[2:]
        self._inclines[i] = np.array([tile.incline for tile in ground.tiles])
        return xs, ys

    def begin(self, i: int, ground: terrain_mod.TileTerrain, state: Any = None) -> None:
        """Episode ``i`` starts on ``ground`` at its run-up, in ``state`` (default: the
        spec's start state)."""
        self.grounds[i] = ground
        xs, ys = self._index(i)
        k = simulate.padded_breakpoints(xs.size)
        if self._xs is None or k > self._xs.shape[1]:
            width = max(k, 0 if self._xs is None else self._xs.shape[1])
            old_xs, old_ys = self._xs, self._ys
            self._xs = np.full((self.n, width), np.inf)
            self._ys = np.zeros((self.n, width))
            if old_xs is not None:
                self._xs[:, :old_xs.shape[1]], self._ys[:, :old_ys.shape[1]] = old_xs, old_ys
                self._ys[:, old_ys.shape[1]:] = old_ys[:, -1:]
        self._xs[i] = np.inf
        self._xs[i, :xs.size], self._ys[i, :ys.size], self._ys[i, ys.size:] = xs, ys, ys[-1]
        self._device_ground = None
        self.x[i] = self.start_state if state is None else np.asarray(state, dtype=np.float64)
        self.foot[i] = (ground.start_x, 0.0)
        self.t[i] = self.t_last[i] = 0.0
        self.steps[i] = 0
        self.outcome[i] = "running"

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Hold ``actions`` (n, n_control), clipped to the bound, for one control period;
        returns ``(reward, terminated, truncated)``, each of shape (n,)."""
        u = np.clip(np.asarray(actions, dtype=np.float64).reshape(self.n, -1), -self.limit,
                    self.limit)
        if self._device_ground is None:
            self._device_ground = terrain_mod.Terrain(jnp.asarray(self._xs),
                                                      jnp.asarray(self._ys))
        res = jax.device_get(self.piece(jnp.asarray(u), jnp.asarray(self.x),
                                        self._device_ground, jnp.asarray(self.foot)))
        struck = res.n_impacts > 0
        self.t_last = np.where(struck, self.t + res.last_impact, self.t_last)
        self.t = self.t + res.time
        self.steps = self.steps + res.n_impacts
        self.x, self.foot = np.array(res.x), np.array(res.foot)
        reward = np.array(res.value)
        names = _OUTCOMES[np.asarray(res.outcome)]
        stalled = (names == "success") & (self.t - self.t_last > self.options.max_step_time)
        names[stalled] = "no_impact"
        terminated = np.isin(names, FAILURES)
        reward[terminated] -= self.fall_penalty
        arrived = ~terminated & (self.foot[:, 0] >= self._end_x)
        timed_out = ~terminated & ~arrived & (self.t >= self.time_limit - 0.5 * self.dt)
        self.outcome[terminated] = names[terminated]
        self.outcome[arrived], self.outcome[timed_out] = "success", "time_limit"
        truncated = arrived | timed_out
        return reward, terminated, truncated

    def incline(self, i: int) -> float:
        """The incline of the tile under episode ``i``'s stance foot (the run-up: 0)."""
        x = self.foot[i, 0]
        if x < 0.0:
            return 0.0
        tile = np.searchsorted(self._edges[i], x, side="right")
        return float(self._inclines[i][min(tile, self._inclines[i].size - 1)])

    def observations(self) -> np.ndarray:
        """(n, n_obs): every episode's state (and, observed, its incline)."""
        if not self.observe_incline:
            return self.x.copy()
        return np.column_stack([self.x, [self.incline(i) for i in range(self.n)]])

    def observation(self, i: int) -> np.ndarray:
        return self.observations()[i]

    def infos(self, episodes: Any = slice(None)) -> dict[str, np.ndarray]:
        """The ``episodes``' (default: every episode's) outcome, clock, distance from the
        start, heel strikes and incline, one array per key."""
        idx = np.arange(self.n)[episodes]
        return {"outcome": self.outcome[idx], "time": self.t[idx],
                "distance": self.foot[idx, 0] - self._start_x[idx], "steps": self.steps[idx],
                "incline": np.array([self.incline(i) for i in idx])}

    def info(self, i: int) -> dict:
        """Episode ``i``'s :meth:`infos`, as Python values."""
        return {key: values.item() for key, values in self.infos([i]).items()}
