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

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from manifold_control import terrain as terrain_mod
from manifold_control.envs.episodes import Episodes, HeldAction, draw_terrain

__all__ = ["HeldAction", "WalkerEnv"]


def load_terrain(terrain: Any) -> terrain_mod.TileTerrain | None:
    """A ``TileTerrain``, a terrain JSON path, or ``None``."""
    return terrain_mod.load(terrain) if isinstance(terrain, str) else terrain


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
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}: only 'rgb_array' is supported")
        self.episodes = Episodes(model, 1, control_period=control_period, dt=dt,
                                 time_limit=time_limit, fall_penalty=fall_penalty,
                                 observe_incline=observe_incline)
        self.walker, self.control_period, self.dt = self.episodes.walker, control_period, dt
        self.render_mode = render_mode
        self._fixed = load_terrain(terrain)
        limit = self.episodes.limit
        self.action_space = spaces.Box(-limit, limit, (self.walker.n_control,), np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, (self.episodes.n_obs,),
                                            np.float64)
        self._started = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A new episode at the start of the run-up. ``options``: ``terrain`` (a
        ``TileTerrain`` or a JSON path) for this episode, ``state`` (a start state)."""
        super().reset(seed=seed)
        options = options or {}
        ground = load_terrain(options.get("terrain", self._fixed))
        if ground is None:
            ground = draw_terrain(self.episodes.spec, self.np_random)
        self.episodes.begin(0, ground, options.get("state"))
        self._started = True
        return self.episodes.observation(0), self.episodes.info(0)

    def step(self, action):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        reward, terminated, truncated = self.episodes.step(np.asarray(action)[None])
        e = self.episodes
        return (e.observation(0), float(reward[0]), bool(terminated[0]), bool(truncated[0]),
                e.info(0))

    def render(self):
        if self.render_mode != "rgb_array" or not self._started:
            return None
        from manifold_control.viz.frame import render_rgb

        e = self.episodes
        return render_rgb(self.walker, e.x[0], e.foot[0], e.grounds[0],
                          label=f"t = {e.t[0]:.2f} s")
