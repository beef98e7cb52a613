"""A Gymnasium environment for every registered walker, on the package's own simulator.

An episode walks the walker over a rough terrain (a new one per episode, drawn from the
walker's experiment kind and seeded by ``reset(seed=...)``, or a fixed one). An action
is the walker's torques, clipped to the spec's bound and held for one control period
(``control_period``, default 10 ms), over which :func:`manifold_control.simulate.rollout`
integrates the hybrid dynamics with RK4 steps of ``dt`` and its impacts located inside
the step. Consecutive periods continue from the state and stance foot where the last
ended, on the same step grid: the episode's trajectory is the one ``rollout`` computes
for the same torques in one piece (tested).

* **Observation**: the walker's state (its module docstring gives the order), and with
  ``observe_incline`` the incline under the stance foot (off by default: the paper's
  controllers are blind).
* **Reward**: the experiment's reward ``r(x, u)`` integrated over the period (compass:
  forward hip progress minus effort; RABBIT and three-link: eq. 8), minus
  ``fall_penalty`` on a fall.
* **Termination**: ``fall``, ``backwards``, ``diverged``, or no heel strike for the
  simulator's ``max_step_time`` (``no_impact``). **Truncation**: the stance foot reaches the
  terrain's end, or ``time_limit`` seconds pass. ``info`` carries ``outcome``, ``time``,
  ``distance`` (of the stance foot from its start), ``steps`` (heel strikes) and
  ``incline``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces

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


class WalkerEnv(gym.Env):
    """One walker on rough terrain (see the module docstring).

    Args:
        model: the walker's registry name (``compass``, ``rabbit``, ``threelink``).
        control_period: how long an action is held (s); a whole number of ``dt``.
        dt: the RK4 step (s).
        time_limit: truncation after this many simulated seconds.
        fall_penalty: subtracted from the reward of the step that fails.
        observe_incline: append the incline under the stance foot to the observation.
        terrain: a fixed terrain (a :class:`~manifold_control.terrain.TileTerrain` or a
            terrain JSON path) instead of a new rough terrain per episode.
        render_mode: ``None`` or ``"rgb_array"``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, model: str = "compass", *, control_period: float = 0.01,
                 dt: float = 2e-3, time_limit: float = 60.0, fall_penalty: float = 10.0,
                 observe_incline: bool = False,
                 terrain: terrain_mod.TileTerrain | str | None = None,
                 render_mode: str | None = None):
        self.spec_ = specs.get(model)
        self.walker = walkers.get(model)
        self.n_sub = round(control_period / dt)
        if self.n_sub < 1 or not math.isclose(self.n_sub * dt, control_period, rel_tol=1e-9):
            raise ValueError(f"control_period {control_period} s is not a whole number of "
                             f"dt = {dt} s steps")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}: only 'rgb_array' is supported")
        self.control_period, self.dt, self.time_limit = control_period, dt, time_limit
        self.fall_penalty, self.observe_incline = fall_penalty, observe_incline
        self.render_mode = render_mode
        self._fixed = terrain_mod.load(terrain) if isinstance(terrain, str) else terrain
        self._policy = HeldAction(self.walker.n_control)
        self._options = simulate.SimOptions(dt=dt, max_impacts=4)
        self._piece = simulate.piece_function(self.walker, self._policy, seconds=control_period,
                                              options=self._options,
                                              reward=self.spec_.reward)
        self._start = self.spec_.start_state()
        limit = self.spec_.torque_limit
        self.action_space = spaces.Box(-limit, limit, (self.walker.n_control,), np.float64)
        n_obs = self.walker.n_state + int(observe_incline)
        self.observation_space = spaces.Box(-np.inf, np.inf, (n_obs,), np.float64)
        self._ground: terrain_mod.TileTerrain | None = None

    # --- Gymnasium API ---------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A new episode at the start of the run-up. ``options``: ``terrain`` (a
        ``TileTerrain`` or a JSON path) for this episode, ``state`` (a start state)."""
        super().reset(seed=seed)
        options = options or {}
        ground = options.get("terrain", self._fixed)
        if isinstance(ground, str):
            ground = terrain_mod.load(ground)
        if ground is None:
            ground = terrain_mod.rough(int(self.np_random.integers(2**31)),
                                       **self.spec_.terrain)
        self._ground = ground
        self._arrays = ground.to_arrays()
        self._padded = simulate.pad_ground(self._arrays)
        start = options.get("state", self._start)
        self._x = np.array(start, dtype=np.float64)
        self._foot = np.array([ground.start_x, 0.0])
        self._t = self._t_last = 0.0
        self._steps = 0
        self._outcome = "running"
        return self._observation(), self._info()

    def step(self, action):
        if self._ground is None:
            raise RuntimeError("call reset() before step()")
        low, high = self.action_space.low, self.action_space.high
        u = np.clip(np.asarray(action, dtype=np.float64).reshape(self.action_space.shape),
                    low, high)
        res = jax.device_get(self._piece(u, self._x, self._padded, self._foot))
        if res.n_impacts:
            self._t_last = self._t + float(res.last_impact)
        self._t += float(res.time)
        self._steps += int(res.n_impacts)
        self._x, self._foot = res.x, res.foot
        outcome = simulate.outcome_name(res.outcome)
        if outcome == "success" and self._t - self._t_last > self._options.max_step_time:
            outcome = "no_impact"
        reward = float(res.value)
        terminated = outcome in FAILURES
        if terminated:
            reward -= self.fall_penalty
            self._outcome = outcome
        truncated = False
        if not terminated:
            if float(self._foot[0]) >= self._ground.end_x:
                truncated, self._outcome = True, "success"
            elif self._t >= self.time_limit - 0.5 * self.dt:
                truncated, self._outcome = True, "time_limit"
        return self._observation(), reward, terminated, truncated, self._info()

    def render(self):
        if self.render_mode != "rgb_array" or self._ground is None:
            return None
        from manifold_control.viz.frame import render_rgb

        return render_rgb(self.walker, self._x, self._foot,
                          self._ground, label=f"t = {self._t:.2f} s")

    # --- helpers ---------------------------------------------------------------------
    def _incline(self) -> float:
        """The incline of the tile under the stance foot (the run-up: 0)."""
        x, edge = float(self._foot[0]), 0.0
        for tile in self._ground.tiles:
            edge += tile.length
            if x < edge:
                return tile.incline if x >= 0.0 else 0.0
        return self._ground.tiles[-1].incline

    def _observation(self) -> np.ndarray:
        obs = np.array(self._x, dtype=np.float64)
        if self.observe_incline:
            obs = np.append(obs, self._incline())
        return obs

    def _info(self) -> dict:
        return {"outcome": self._outcome, "time": self._t,
                "distance": float(self._foot[0]) - self._ground.start_x,
                "steps": self._steps, "incline": self._incline()}
