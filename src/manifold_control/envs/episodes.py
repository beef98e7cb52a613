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
        self.outcome = ["running"] * n
        self.grounds: list[terrain_mod.TileTerrain | None] = [None] * n
        self._xs = self._ys = None  # (n, K) padded breakpoints of every episode's terrain
        self._device_ground = None

    def begin(self, i: int, ground: terrain_mod.TileTerrain, state: Any = None) -> None:
        """Episode ``i`` starts on ``ground`` at its run-up, in ``state`` (default: the
        spec's start state)."""
        self.grounds[i] = ground
        arrays = ground.to_arrays()
        xs, ys = np.asarray(arrays.xs), np.asarray(arrays.ys)
        k = simulate.pad_ground(arrays).xs.shape[-1]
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
        terminated = np.zeros(self.n, bool)
        truncated = np.zeros(self.n, bool)
        for i in range(self.n):
            name = simulate.outcome_name(res.outcome[i])
            if name == "success" and self.t[i] - self.t_last[i] > self.options.max_step_time:
                name = "no_impact"
            if name in FAILURES:
                terminated[i], self.outcome[i] = True, name
                reward[i] -= self.fall_penalty
            elif self.foot[i, 0] >= self.grounds[i].end_x:
                truncated[i], self.outcome[i] = True, "success"
            elif self.t[i] >= self.time_limit - 0.5 * self.dt:
                truncated[i], self.outcome[i] = True, "time_limit"
        return reward, terminated, truncated

    def incline(self, i: int) -> float:
        """The incline of the tile under episode ``i``'s stance foot (the run-up: 0)."""
        x, edge = float(self.foot[i, 0]), 0.0
        if x < 0.0:
            return 0.0
        for tile in self.grounds[i].tiles:
            edge += tile.length
            if x < edge:
                return tile.incline
        return self.grounds[i].tiles[-1].incline

    def observation(self, i: int) -> np.ndarray:
        obs = self.x[i].copy()
        return np.append(obs, self.incline(i)) if self.observe_incline else obs

    def info(self, i: int) -> dict:
        return {"outcome": self.outcome[i], "time": float(self.t[i]),
                "distance": float(self.foot[i, 0]) - self.grounds[i].start_x,
                "steps": int(self.steps[i]), "incline": self.incline(i)}
