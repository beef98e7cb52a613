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
terrains by the environment's own episodes, so both families are scored by one code;
:func:`walk_mfpt` does the same for the mean first passage time on long pieces of a
stationary terrain.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np

from manifold_control import simulate
from manifold_control import stochastic_terrain as st
from manifold_control import terrain as terrain_mod
from manifold_control.analysis import markov

#: the episode outcomes that end a walk without a failure (censored walks)
NOT_FAILED = ("success", "time_limit", "running")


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
    """One episode per terrain, with the settings of ``env`` (a
    :class:`~manifold_control.envs.WalkerEnv`: walker, control period, RK4 step, time
    limit, fall penalty, observation), under ``act(observations) -> actions``; returns
    ``success_rate``, ``outcomes`` (counts), ``n``, and per episode ``episodes``
    (``outcome``, ``distance``, ``time``, ``steps``, ``return``). ``state``: the start
    state (default: the environment's).

    The episodes run together, one batched rollout piece per control period for all of
    them (:class:`~manifold_control.envs.episodes.Episodes`), so ``act`` is given the
    (n, n_obs) observations of every episode and returns (n, n_control) actions (or one
    action for all); an episode that has ended is no longer scored.
    """
    from manifold_control.envs.episodes import Episodes

    e, n = env.episodes, len(terrains)
    many = Episodes(e.spec.model, n, control_period=e.control_period, dt=e.dt,
                    time_limit=e.time_limit, fall_penalty=e.fall_penalty,
                    observe_incline=e.observe_incline)
    for i, ground in enumerate(terrains):
        many.begin(i, ground, state)
    running, totals, rows, k = np.ones(n, bool), np.zeros(n), [None] * n, 0
    while running.any() and (max_steps is None or k < max_steps):
        obs = many.observations()
        actions = np.array(np.broadcast_to(np.asarray(act(obs), dtype=np.float64),
                                           (n, many.walker.n_control)))
        actions[~running] = 0.0
        reward, terminated, truncated = many.step(actions)
        totals[running] += reward[running]
        k += 1
        for i in np.flatnonzero(running & (terminated | truncated)):
            rows[i], running[i] = _row(many.info(int(i)), totals[i]), False
    for i in np.flatnonzero(running):
        rows[i] = _row(many.info(int(i)), totals[i])
    outcomes = Counter(r["outcome"] for r in rows)
    return {"success_rate": outcomes["success"] / max(len(rows), 1),
            "outcomes": dict(outcomes), "n": len(rows), "episodes": rows}


def walk_mfpt(env, act: Callable[[np.ndarray], Any], walk: st.InclineWalk, *, terrains: int,
              tiles: int, first_seed: int, state: Any = None,
              confidence: float = 0.95) -> dict:
    """Mean first passage time (heel strikes per failure) of a policy on ``terrains``
    long pieces of the terrain ``walk`` (``tiles`` tiles each, the seeds ``first_seed``,
    ``first_seed + 1``, ...), each walked once by :func:`evaluate` in ``env`` from
    ``state``.

    Each piece starts at the level nearest the run-up's incline (0) and walks from there
    by ``walk``'s steps: the walker meets no incline change larger than the terrain's
    own, as a walker entering the terrain from level ground. (A first level drawn from
    the stationary distribution would put a jump of up to the whole range after the
    flat run-up, and a controller that follows gradual changes fails there at once.)

    The estimator is the Monte Carlo one of :mod:`manifold_control.analysis.mfpt`
    (failures over strides, a Poisson rate): an episode that reaches its piece's end or
    the time limit counts its strides without a failure. So any policy of the
    environments, a trained network's as well as the package's controllers through
    :class:`FeedbackPolicy`, is measured by the same episodes.

    Returns:
        ``mfpt`` (``inf`` without a failure), ``ci_low``, ``ci_high`` (the
        ``confidence`` interval), ``falls``, ``strides``, ``outcomes`` (counts),
        ``mean_distance`` (m) and the arguments that name the terrains.
    """
    level = int(np.argmin(np.abs(walk.levels)))
    grounds = [walk.tiles(tiles, seed=first_seed + i, start_level=level)
               for i in range(terrains)]
    scored = evaluate(env, act, grounds, state=state)
    episodes = scored["episodes"]
    falls = sum(r["outcome"] not in NOT_FAILED for r in episodes)
    strides = int(sum(r["steps"] for r in episodes))
    est, lo, hi = markov.mfpt_interval(falls, strides, confidence)
    return {"mfpt": est, "ci_low": lo, "ci_high": hi, "falls": falls, "strides": strides,
            "outcomes": scored["outcomes"],
            "mean_distance": float(np.mean([r["distance"] for r in episodes])),
            "terrains": terrains, "tiles": tiles, "first_seed": first_seed,
            "walk": walk.to_json()}


def _row(info: dict, total: float) -> dict:
    return {"outcome": info["outcome"], "distance": info["distance"], "time": info["time"],
            "steps": info["steps"], "return": float(total)}
