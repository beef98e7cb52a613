"""Stochastic search on the gains (the paper's compass-gait learner, Sec. IV-A).

"G was modified to G_tent = G + eta dG, with eta = 0.1 and dG drawn at random from a
multinormal distribution with unit covariance. The new policy's performance was
measured as a sum of all the rewards along 20 steps. If the value of this new policy
was bigger than the present one, it was adopted, otherwise it was rejected. Then, a new
dG was drawn, and the process repeated itself."

The value of a candidate is the mean, over ``starts`` start states (the ring's own and
perturbed copies), of the rewards summed along ``horizon_steps`` steps, minus
``fall_penalty`` for a walk that fails, minus (when ``steadiness_weight`` > 0) a per-step
penalty on the change of the post-impact state from one step to the next, which is zero
on a period-one gait and large on a period-doubled or chaotic one.

With ``incline_offsets`` other than ``(0.0,)`` every start state is also walked on the
training incline plus each offset (one batched rollout) and the value is the mean over
all of them: gains that only suit the training incline score lower than gains with a
wide margin of stability (Sec. III-C.1: "would reestablish a wide margin of stability").

The batched variant draws ``batch`` candidates at once, evaluates them in one vmapped
rollout and adopts the best if it beats the current value (``batch = 1`` is the paper's
search exactly). All randomness comes from ``numpy.random.default_rng(seed)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from manifold_control import simulate, terrain
from manifold_control.control import manifold
from manifold_control.walkers import base


@dataclass(frozen=True)
class RandomSearchConfig:
    """Parameters of the search (defaults: the paper's)."""

    eta: float = 0.1  #: step size of the perturbation
    gain_unit: float = 10.0  #: the unit (N m) in which dG has unit covariance
    adoptions: int = 3  #: adoptions per shaping iteration
    horizon_steps: int = 20  #: the value sums the rewards along this many steps
    max_draws: int = 300  #: give up the iteration after this many candidates
    batch: int = 1  #: candidates evaluated together (1 = the paper's sequential search)
    fall_penalty: float = 10.0  #: subtracted from the value of a walk that fails
    steadiness_weight: float = 20.0  #: per-step penalty on |M (x+_k - x+_(k-1))|^2
    #: the steadiness penalty skips the first ``steadiness_from`` jumps (0: every step, the
    #: transient from the start state included). Measured on the compass experiment (seed
    #: 0, 5 ms): 10 (only period-2 or chaotic gaits charged) gave a composite of 1/20 rough
    #: terrains vs 11/20, so the default charges every step
    steadiness_from: int = 0
    starts: int = 1  #: start states per evaluation: the ring's own, plus perturbed copies
    start_noise: float = 0.02  #: std of the start perturbations, in scaled state units
    seconds_per_step: float = 2.0  #: time bound per step of the horizon
    #: the value is also averaged over these offsets of the incline (``(0.0,)``: the
    #: training incline only, the paper's); e.g. ``(-0.01, 0.0, 0.01)`` rewards gains
    #: that also walk on the neighbouring inclines (a wide margin of stability). Measured
    #: on the compass experiment (seed 0, ridge 1e-4): (-0.01, 0, 0.01) made the composite
    #: worse (0/20 rough terrains vs 11-13/20), and so did (-0.02, ..., 0.02) (0/20 at
    #: dt 10 ms, against 6/20), so the default stays the paper's
    incline_offsets: tuple[float, ...] = (0.0,)


@dataclass(frozen=True)
class SearchResult:
    gains: np.ndarray
    value: float  #: value of the adopted gains
    initial_value: float
    draws: int
    adoptions: int
    history: tuple[float, ...]  #: value after each adoption


def _start_states(x0, scale, config, seed=12345):
    """The ring's start state and ``starts - 1`` perturbed copies (fixed for a search)."""
    rng = np.random.default_rng(seed)
    x0 = np.asarray(x0, dtype=float)
    noise = rng.standard_normal((config.starts - 1, x0.size)) * (config.start_noise /
                                                                 np.asarray(scale))
    return np.concatenate([x0[None], x0[None] + noise])


def _values(walker, reward, params_batch, starts, incline, config, dt):
    """Mean value over the start states (and incline offsets) of each of B controllers."""
    b, k = params_batch.gains.shape[0], starts.shape[0]
    offsets = tuple(config.incline_offsets) or (0.0,)
    n_inc = len(offsets)
    opts = simulate.SimOptions(dt=dt, stop_after=config.horizon_steps,
                               max_impacts=config.horizon_steps, early_exit=True)
    rep = jax.tree_util.tree_map(lambda a: jnp.repeat(a, k * n_inc, axis=0), params_batch)
    x0 = jnp.tile(jnp.repeat(jnp.asarray(starts), n_inc, axis=0), (b, 1))
    if n_inc == 1:
        ground, batch_ground = terrain.slope(incline + offsets[0]), False
    else:
        ground = terrain.stack([terrain.slope(incline + off) for off in offsets] * (b * k))
        batch_ground = True
    res = simulate.rollout_batch(
        walker, manifold.action, rep, x0, ground=ground,
        seconds=config.horizon_steps * config.seconds_per_step, options=opts, reward=reward,
        batch_params=True, batch_ground=batch_ground)
    ok = (np.asarray(res.outcome) == base.RUNNING) & (
        np.asarray(res.n_impacts) >= config.horizon_steps)
    value = np.where(ok, np.asarray(res.value), np.asarray(res.value) - config.fall_penalty)
    if config.steadiness_weight:
        value = value - config.steadiness_weight * _unsteadiness(
            res, np.asarray(params_batch.scale[0]), config.steadiness_from)
    return value.reshape(b, k * n_inc).mean(axis=1)


def _unsteadiness(res: simulate.Rollout, scale: np.ndarray, skip: int = 0) -> np.ndarray:
    """Sum over steps k > skip of |M (x+_k - x+_(k-1))|^2 (x+_0 the start state): zero on
    a period-one gait."""
    posts = np.concatenate([np.asarray(res.x0)[:, None], np.asarray(res.impacts.x_post)], axis=1)
    jumps = np.sum((np.diff(posts, axis=1) * scale) ** 2, axis=2)
    return np.nansum(jumps[:, skip:], axis=1)


def evaluate(walker: base.Walker, reward, params: manifold.ManifoldParams, x0, *,
             incline: float, config: RandomSearchConfig = RandomSearchConfig(),
             dt: float = simulate.SimOptions().dt) -> float:
    """The value of one controller: rewards summed over ``horizon_steps`` steps."""
    batch = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], params)
    starts = _start_states(x0, params.scale, config)
    return float(_values(walker, reward, batch, starts, incline, config, dt)[0])


def improve(walker: base.Walker, reward, params: manifold.ManifoldParams, x0, *,
            incline: float, seed: int | np.random.SeedSequence,
            config: RandomSearchConfig = RandomSearchConfig(),
            dt: float = simulate.SimOptions().dt) -> SearchResult:
    """Draw perturbations of the gains until ``config.adoptions`` improved the value."""
    rng = np.random.default_rng(seed)
    x0 = jnp.asarray(x0, jnp.float64)
    gains = np.asarray(params.gains)
    stack = jax.tree_util.tree_map(
        lambda a: jnp.broadcast_to(jnp.asarray(a), (config.batch,) + jnp.shape(a)), params)
    starts = _start_states(x0, params.scale, config)
    current = evaluate(walker, reward, params, x0, incline=incline, config=config, dt=dt)
    initial, history, draws, adopted = current, [], 0, 0
    while adopted < config.adoptions and draws < config.max_draws:
        step = config.eta * config.gain_unit
        cand = gains[None] + step * rng.standard_normal((config.batch,) + gains.shape)
        values = _values(walker, reward, stack._replace(gains=jnp.asarray(cand)), starts,
                         incline, config, dt)
        draws += config.batch
        best = int(np.argmax(values))
        if values[best] > current:
            gains, current = cand[best], float(values[best])
            adopted += 1
            history.append(current)
    return SearchResult(gains, current, initial, draws, adopted, tuple(history))


def make_improve(walker: base.Walker, reward, *, config: RandomSearchConfig,
                 dt: float, seed: tuple[int, ...]):
    """A learner for :func:`manifold_control.learning.shaping.shape`: the paper's
    compass-gait search (Sec. IV-A) on the new incline.

    ``improve(ring, incline, iteration, draw=0) -> (gains, report)`` runs :func:`improve`
    from the ring's gains and start state; iteration k draws from
    ``SeedSequence([*seed, k])``, so a resumed run repeats it exactly, and its d-th fresh
    draw (``draw=d`` > 0, a shaping branch going back) from ``SeedSequence([*seed, k, d])``.
    The report holds the draws, the adoptions and the value before and after.
    """

    def fn(prev, incline: float, k: int, draw: int = 0):
        entropy = [*seed, k, draw] if draw else [*seed, k]
        res = improve(walker, reward, prev.params, prev.start_state, incline=incline,
                      seed=np.random.SeedSequence(entropy), config=config, dt=dt)
        return res.gains, {"search_draws": res.draws, "search_adoptions": res.adoptions,
                           "value_before": res.initial_value, "value_after": res.value}

    return fn
