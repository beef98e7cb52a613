"""The package's controllers as policies of the environments, and one scoring loop for
every policy.

:class:`FeedbackPolicy` turns any ``u = policy(params, x)`` of this package (a ring or
composite, eqs. 1-3; the HZD controller; the passive walker) into a function of the
environment's observation. In an environment the action is held for the control period
(a zero-order hold), so a controller that acts continuously in ``simulate.rollout`` is
evaluated here at the period's start only; a period of one RK4 step keeps it closest.
Load a controller file or a built-in by name with
``manifold_control.experiments.walking.load_named_controller``.

:func:`evaluate` scores any policy (these, or a trained network's ``predict``) on given
terrains by the environment's own episodes, so both families are scored by one code.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np

from manifold_control import simulate
from manifold_control import terrain as terrain_mod


class FeedbackPolicy:
    """``action = policy(params, state)`` of an observation (the state is its first
    ``n_state`` entries; batched observations give batched actions)."""

    def __init__(self, policy: simulate.Policy, params: Any, n_state: int):
        self.n_state = n_state
        act = jax.jit(lambda x: policy(params, x))
        self._one = act
        self._many = jax.jit(jax.vmap(lambda x: policy(params, x)))

    def __call__(self, obs: Any) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float64)[..., :self.n_state]
        return np.asarray(self._one(x) if x.ndim == 1 else self._many(x))


def evaluate(env, act: Callable[[np.ndarray], Any], terrains: Sequence[terrain_mod.TileTerrain],
             *, state: Any = None, max_steps: int | None = None) -> dict:
    """One episode of ``env`` (a :class:`~manifold_control.envs.WalkerEnv`) per terrain
    under ``act(observation) -> action``; returns ``success_rate``, ``outcomes`` (counts),
    ``n``, and per episode ``episodes`` (``outcome``, ``distance``, ``time``, ``steps``,
    ``return``). ``state``: the start state (default: the environment's)."""
    rows = []
    for ground in terrains:
        options = {"terrain": ground} | ({} if state is None else {"state": state})
        obs, info = env.reset(options=options)
        total, k = 0.0, 0
        while max_steps is None or k < max_steps:
            obs, reward, terminated, truncated, info = env.step(act(obs))
            total, k = total + reward, k + 1
            if terminated or truncated:
                break
        rows.append({"outcome": info["outcome"], "distance": info["distance"],
                     "time": info["time"], "steps": info["steps"], "return": total})
    outcomes = Counter(r["outcome"] for r in rows)
    return {"success_rate": outcomes["success"] / max(len(rows), 1),
            "outcomes": dict(outcomes), "n": len(rows), "episodes": rows}
