"""A vectorized environment: many episodes of one walker in one batched rollout per step.

:class:`WalkerVectorEnv` is a :class:`gymnasium.vector.VectorEnv` whose step is one call
of the compiled, batched rollout piece for every episode at once (``vmap`` over the
episodes' states, stance feet, actions and terrains), instead of one call per episode
as :class:`gymnasium.vector.SyncVectorEnv` of :class:`WalkerEnv` makes. Episodes end and
restart on their own (Gymnasium's ``NEXT_STEP`` autoreset: the step after an episode's
end returns the first observation of the next, with reward 0). The physics and the
episodes are those of :class:`~manifold_control.envs.walker_env.WalkerEnv`
(:mod:`manifold_control.envs.episodes`).
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from manifold_control import terrain as terrain_mod
from manifold_control.envs.episodes import Episodes, draw_terrain
from manifold_control.envs.walker_env import load_terrain


class WalkerVectorEnv(VectorEnv):
    """``num_envs`` episodes of walker ``model``; the other arguments are
    :class:`~manifold_control.envs.walker_env.WalkerEnv`'s (no rendering)."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, model: str = "compass", num_envs: int = 16, *,
                 control_period: float = 0.01, dt: float = 2e-3, time_limit: float = 60.0,
                 fall_penalty: float = 10.0, observe_incline: bool = False,
                 terrain: terrain_mod.TileTerrain | str | None = None):
        self.num_envs = num_envs
        self.episodes = Episodes(model, num_envs, control_period=control_period, dt=dt,
                                 time_limit=time_limit, fall_penalty=fall_penalty,
                                 observe_incline=observe_incline)
        limit, nc = self.episodes.limit, self.episodes.walker.n_control
        self.single_action_space = spaces.Box(-limit, limit, (nc,), np.float64)
        self.single_observation_space = spaces.Box(-np.inf, np.inf, (self.episodes.n_obs,),
                                                   np.float64)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self._fixed = load_terrain(terrain)
        self._rngs = [np.random.default_rng() for _ in range(num_envs)]
        self._ended = np.zeros(num_envs, bool)

    def _begin(self, i: int) -> None:
        ground = self._fixed or draw_terrain(self.episodes.spec, self._rngs[i])
        self.episodes.begin(i, ground)

    def _infos(self) -> dict:
        """Gymnasium's vector infos: every key of the episodes' infos, and its mask ``_key``
        (every episode has every key)."""
        infos: dict = {}
        for key, values in self.episodes.infos().items():
            infos[key], infos[f"_{key}"] = values, np.ones(self.num_envs, bool)
        return infos

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        """Every episode anew; ``seed`` S seeds episode i's terrains with S + i (a list:
        one seed each)."""
        super().reset(seed=seed if isinstance(seed, int) else None)
        if seed is not None:
            seeds = [seed + i for i in range(self.num_envs)] if isinstance(seed, int) else seed
            self._rngs = [np.random.default_rng(s) for s in seeds]
        for i in range(self.num_envs):
            self._begin(i)
        self._ended[:] = False
        return self.episodes.observations(), self._infos()

    def step(self, actions):
        reward, terminated, truncated = self.episodes.step(actions)
        for i in np.flatnonzero(self._ended):  # NEXT_STEP autoreset
            self._begin(int(i))
            reward[i], terminated[i], truncated[i] = 0.0, False, False
        self._ended = terminated | truncated
        return self.episodes.observations(), reward, terminated, truncated, self._infos()
