"""The one simulator for every walker: fixed-step RK4 with impacts located inside the step.

A rollout integrates a :class:`~manifold_control.walkers.base.Walker` under a policy
``u = policy(params, x)`` over a terrain. Each step of length ``dt`` is a classical
Runge-Kutta step. When the guard (swing-foot height above the ground,
:func:`guard`) crosses zero downward with the walker :meth:`armed`, the impact is
located *inside* the step:

1. the root of the guard along the step's cubic Hermite interpolant is found by Newton's
   method (no extra dynamics evaluations);
2. the state at that time is recomputed by an RK4 step of the shortened length, and one
   last Newton correction on that re-integration makes the event time consistent with
   the integrator to round-off (~1e-14 s). That correction is written so that automatic
   differentiation yields the implicit-function derivative of the event time,
   ``d tau = -(g_x dx) / (g_x f)``, hence the saltation jump of the sensitivities;
3. the reset (impact map with relabeling) is applied, the stance foot moves to the old
   swing foot, and the rest of the step is integrated.

The integrated state is augmented with the running value ``V = int r(x, u) dt`` (eq. 4
of Erez & Smart 2007) and effort ``E = int u.u dt``, so both are exact integrals of the
RK4 solution, including the event-time dependence at every impact.

A rollout ends with a named outcome (:data:`~manifold_control.walkers.base.OUTCOME_NAMES`):
``success`` (ran its time, reached ``goal_x`` or took ``stop_after`` steps), ``fall``,
``no_impact`` (no heel strike within ``max_step_time``), ``backwards``, ``diverged``
(non-finite state), ``too_slow`` (strides shorter than ``SimOptions.min_stride`` seconds
kept the walker from reaching its time bound: stuttering, not a gait).

Everything is a pure JAX function: ``jit``-compiled with the walker, policy, reward and
options static, differentiable in forward and reverse mode, and batched with
:func:`rollout_batch`. Rollouts that differ only in their bounds (time, impact count)
or in their terrain's length share one compiled program (:func:`_prepare`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array, lax

from manifold_control import profiling
from manifold_control import terrain as terrain_mod
from manifold_control.walkers import base

Policy = Callable[[Any, Array], Array]
Reward = Callable[[base.Walker, Array, Array], Array]


def prepared_policy(policy: Policy, params: Any) -> tuple[Policy, Any]:
    """What a rollout evaluates for ``policy`` at ``params``.

    A policy with a ``prepare(params) -> (policy, params)`` attribute (the manifold
    controller's :func:`~manifold_control.control.manifold.action`, whose eq. 3 has
    terms that depend on the parameters only) is evaluated as what that returns, computed
    once per rollout outside the integration loop; it must give the same actions to
    round-off and the same derivatives. Any other policy is evaluated as it is.
    """
    prepare = getattr(policy, "prepare", None)
    return prepare(params) if prepare is not None else (policy, params)


#: Newton iterations on the Hermite interpolant when locating an impact
_HERMITE_ITERS = 6
#: then Newton iterations on the re-integrated step (no derivatives)
_REFINE_ITERS = 2
#: integration steps per inner loop (at most one impact is resolved per inner loop)
_CHUNK = 16
#: recorded states whose actions are evaluated together (memory bound of ``record``)
_RECORD_BATCH = 256


@dataclass(frozen=True)
class ZeroPolicy:
    """The zero policy ``u = 0`` (the passive walker); its params are ignored."""

    n_control: int

    def __call__(self, params: Any, x: Array) -> Array:
        return jnp.zeros(self.n_control, dtype=x.dtype)


@dataclass(frozen=True)
class SimOptions:
    """Integration and stopping options (static: changing them recompiles, except
    ``stop_after``, ``min_stride`` and ``max_impacts`` up to 64 of an ``early_exit``
    rollout, which are passed as arrays or padded; see :func:`_prepare`).

    Attributes:
        dt: RK4 step (s).
        max_step_time: ``no_impact`` if no heel strike happens within this time (s).
        max_impacts: capacity of the per-impact log (extra impacts are counted, not logged).
        min_stride: shortest stride (s) the loop's bounds are sized for; shorter strides
            end in ``too_slow``.
        stop_after: stop with ``success`` after this many impacts (0 = never).
        record: record the dense trajectory (every step) for drawing.
        early_exit: stop computing once the rollout is done (a ``while_loop``: cheaper,
            forward-mode differentiable only); otherwise a fixed-length ``scan`` (reverse
            mode too). Ignored when ``record`` is set.
    """

    dt: float = 2e-3
    max_step_time: float = 3.0
    max_impacts: int = 64
    min_stride: float = 0.1
    stop_after: int = 0
    record: bool = False
    early_exit: bool = False


class ImpactLog(NamedTuple):
    """Per-impact record; arrays have a leading axis of ``max_impacts``.

    time: impact times; x_pre / x_post: states just before / after (post includes the
    relabeling); foot: the new stance foot's world position; value, effort: the running
    integrals at the impact.
    """

    time: Array
    x_pre: Array
    x_post: Array
    foot: Array
    value: Array
    effort: Array


class Dense(NamedTuple):
    """Dense trajectory, one row per integration step (rows after the end repeat it)."""

    t: Array
    x: Array
    foot: Array
    u: Array


class Rollout(NamedTuple):
    """Result of a rollout (a pytree; batched rollouts have a leading batch axis)."""

    outcome: Array  #: outcome code, index into OUTCOME_NAMES
    n_impacts: Array  #: heel strikes taken
    time: Array  #: time at the end (s)
    x: Array  #: final state (n,)
    foot: Array  #: final stance-foot world position (2,)
    value: Array  #: int_0^time r(x, u) dt
    effort: Array  #: int_0^time u.u dt
    x0: Array  #: initial state
    foot0: Array  #: initial stance foot
    impacts: ImpactLog
    dense: Dense | None


class Limits(NamedTuple):
    """A rollout's bounds as arrays, so that one compiled program serves every bound.

    t_stop: the trajectory finishes once its clock reaches this time (s); n_chunks: the
    loop's length in chunks of ``_CHUNK`` steps (:func:`n_chunks_for`); stop_after:
    ``success`` after this many impacts (0 = never).
    """

    t_stop: Array
    n_chunks: Array
    stop_after: Array


def limits_for(n_steps: int, options: SimOptions) -> Limits:
    """The :class:`Limits` of a rollout of ``n_steps`` steps under ``options``."""
    return Limits(jnp.asarray(n_steps * options.dt - 0.5 * options.dt, jnp.float64),
                  jnp.asarray(n_chunks_for(n_steps, options), jnp.int32),
                  jnp.asarray(options.stop_after, jnp.int32))


class _Carry(NamedTuple):
    z: Array  #: augmented state [x, V, E]
    foot: Array
    t: Array  #: this trajectory's own clock
    t_last: Array  #: time of the last impact
    n_imp: Array
    outcome: Array
    done: Array
    pending: Array  #: a guard crossing was detected in the step from z to z1
    z1: Array  #: end of the pending step (unused when not pending)


def guard(walker: base.Walker, x: Array, foot: Array, ground: terrain_mod.Terrain) -> Array:
    """Swing-foot height above the ground directly below it (m); impact at zero."""
    p = foot + walker.swing_foot(x)
    return p[1] - terrain_mod.height(ground, p[0])


def hip_world(walker: base.Walker, x: Array, foot: Array) -> tuple[Array, Array]:
    """Hip position and velocity in the world frame."""
    pos, vel = walker.hip(x)
    return foot + pos, vel


def closed_loop_field(walker: base.Walker, policy: Policy, params: Any,
                      x: Array) -> tuple[Array, Array]:
    """``(ẋ, u)`` of the closed loop ``ẋ = f(x, sat(policy(params, x)))``, ``u`` the applied
    torques: the commanded ones saturated at the walker's ``torque_limit``
    (:meth:`~manifold_control.walkers.base.Walker.saturate`).

    A policy with a ``closed_loop(walker, params, x) -> (ẋ, u)`` method (e.g. the HZD
    controller, which shares the mass matrix between its torques and the dynamics) is
    asked for both, if it saturates at the walker's limit or below (``torque_limit``);
    any other policy is called and the walker's dynamics applied.
    """
    hook = getattr(policy, "closed_loop", None)
    own = getattr(policy, "torque_limit", None)
    if hook is not None and (walker.torque_limit is None
                             or (own is not None and own <= walker.torque_limit)):
        return hook(walker, params, x)
    u = walker.saturate(policy(params, x))
    return walker.dynamics(x, u), u


def _augmented_field(walker, policy, params, reward):
    n = walker.n_state

    def field(z: Array) -> Array:
        x = z[:n]
        xdot, u = closed_loop_field(walker, policy, params, x)
        r = reward(walker, x, u) if reward is not None else jnp.zeros((), x.dtype)
        return jnp.concatenate([xdot, r[None], jnp.dot(u, u)[None]])

    return field


def rk4(field: Callable[[Any], Any], z: Any, h: Array | float, k1: Any = None) -> Any:
    """One classical Runge-Kutta step of length ``h`` for a pytree state ``z``.

    ``k1`` is ``field(z)`` when the caller has it. The three later stages run in a loop, so
    a compiled program holds one copy of ``field`` per step instead of four: for RABBIT's
    dynamics that shortens compilation by a third (a batched rollout's by almost half)
    at the same speed. The weights and the final sum are the textbook formula's.
    """
    tree = jax.tree_util.tree_map
    if k1 is None:
        k1 = field(z)
    coef = jnp.stack([jnp.asarray(0.5 * h), jnp.asarray(0.5 * h), jnp.asarray(h)])

    def stage(i, ks):
        k_next = field(tree(lambda a, k: a + coef[i] * k[i], z, ks))
        return tree(lambda k, v: k.at[i + 1].set(v), ks, k_next)

    ks = lax.fori_loop(0, 3, stage, tree(
        lambda k: jnp.zeros((4,) + k.shape, k.dtype).at[0].set(k), k1))
    return tree(lambda a, k: a + (h / 6.0) * (k[0] + 2.0 * k[1] + 2.0 * k[2] + k[3]), z, ks)


def _hermite(z0, z1, f0, f1, h, s):
    """Cubic Hermite interpolant of the step and its time derivative at s in [0, h]."""
    t = s / h
    h00, h10 = 2 * t**3 - 3 * t**2 + 1, t**3 - 2 * t**2 + t
    h01, h11 = -2 * t**3 + 3 * t**2, t**3 - t**2
    d00, d10 = (6 * t**2 - 6 * t) / h, 3 * t**2 - 4 * t + 1
    d01, d11 = (-6 * t**2 + 6 * t) / h, 3 * t**2 - 2 * t
    z = h00 * z0 + h10 * h * f0 + h01 * z1 + h11 * h * f1
    dz = d00 * z0 + d10 * f0 + d01 * z1 + d11 * f1
    return z, dz


def _make_step(walker, policy, params, ground, goal_x, reward, options: SimOptions,
               limits: Limits):
    """Build ``advance`` (one plain RK4 step, or idle while an impact is pending),
    ``resolve`` (locate the pending impact inside its step, reset, finish the step),
    the closed loop's ``field`` and ``after_step`` (``advance`` given the step's end)."""
    n = walker.n_state
    dt = options.dt
    field = _augmented_field(walker, policy, params, reward)

    def g_of(z, foot):
        return guard(walker, z[:n], foot, ground)

    def hermite_root(z0, z1, k1, foot):
        # a first estimate of the event time, without derivatives (see the module docstring)
        g0, g1 = g_of(z0, foot), g_of(z1, foot)
        f1 = field(z1)

        def newton(_, s):
            zs, dzs = _hermite(z0, z1, k1, f1, dt, s)
            gs, gds = jax.jvp(lambda zz: g_of(zz, foot), (zs,), (dzs,))
            return jnp.clip(s - gs / gds, 0.0, dt)

        return lax.fori_loop(0, _HERMITE_ITERS, newton, jnp.clip(dt * g0 / (g0 - g1), 0.0, dt))

    def refine(z0, k1, foot, s):
        zs, dzs = jax.jvp(lambda h: rk4(field, z0, h, k1), (s,), (jnp.ones_like(s),))
        gs, gds = jax.jvp(lambda zz: g_of(zz, foot), (zs,), (dzs,))
        return jnp.clip(s - gs / gds, 0.0, dt)

    def checks(c: _Carry, z_new, foot_new, t_new, t_last, n_imp) -> _Carry:
        """Outcome tests after a step, then freeze the trajectory once it is done."""
        x_new = z_new[:n]
        hip_pos, _ = hip_world(walker, x_new, foot_new)
        clearance = hip_pos[1] - terrain_mod.height(ground, hip_pos[0])
        code = walker.fall(x_new, clearance)
        code = jnp.where(t_new - t_last > options.max_step_time, base.NO_IMPACT, code)
        diverged = ~jnp.all(jnp.isfinite(z_new))
        code = jnp.where(diverged, base.DIVERGED, code)
        finished = ((code != base.RUNNING) | (foot_new[0] >= goal_x) | (t_new >= limits.t_stop)
                    | ((limits.stop_after > 0) & (n_imp >= limits.stop_after)))
        frozen = c.done | diverged
        return c._replace(
            z=jnp.where(frozen, c.z, z_new),
            foot=jnp.where(frozen, c.foot, foot_new),
            t=jnp.where(frozen, c.t, t_new),
            t_last=jnp.where(c.done, c.t_last, t_last),
            n_imp=jnp.where(c.done, c.n_imp, n_imp),
            outcome=jnp.where(c.done, c.outcome, code),
            done=c.done | finished,
        )

    def after_step(c: _Carry, z1: Array) -> _Carry:
        """The trajectory after the step from ``c.z`` to ``z1``: that step taken, or, if
        the guard crosses zero in it, the trajectory idling with the impact pending."""
        crossed = ((g_of(c.z, c.foot) > 0) & (g_of(z1, c.foot) <= 0) & walker.armed(z1[:n])
                   & ~c.done & ~c.pending)
        idle = c.pending | crossed
        stepped = checks(c, z1, c.foot, c.t + dt, c.t_last, c.n_imp)
        keep = jax.tree_util.tree_map(lambda a, b: jnp.where(idle, a, b), c, stepped)
        return keep._replace(pending=idle, z1=jnp.where(crossed, z1, c.z1))

    def advance(c: _Carry) -> _Carry:
        return after_step(c, rk4(field, c.z, dt))

    def resolve(c: _Carry):
        """Resolve a pending impact; returns the new carry and its log row (event time,
        x_pre (n), z_post (n+2), new foot (2))."""
        z0, z1, foot = c.z, c.z1, c.foot
        k1 = field(z0)
        consts = lax.stop_gradient((z0, z1, k1, foot))
        s = hermite_root(*consts)
        # Newton on the re-integrated step itself, without derivatives: the derivative of
        # the final correction below is exact only to first order in its distance to the
        # root, so that distance is made round-off small first
        s = lax.fori_loop(0, _REFINE_ITERS,
                          lambda _, s: refine(consts[0], consts[2], consts[3], s), s)
        # one Newton step on the re-integrated state; differentiable (implicit function)
        zm, dzm = jax.jvp(lambda h: rk4(field, z0, h, k1), (s,), (jnp.ones_like(s),))
        gm, gdm = jax.jvp(lambda zz: g_of(zz, foot), (zm,), (dzm,))
        tau = s - gm / gdm
        zm = zm + dzm * (tau - s)
        xm = zm[:n]
        new_foot = foot + walker.swing_foot(xm)
        zp = zm.at[:n].set(walker.reset(xm))
        z_end = rk4(field, zp, dt - tau)
        new = checks(c, z_end, new_foot, c.t + dt, c.t + tau, c.n_imp + 1)
        row = jnp.concatenate([(c.t + tau)[None], xm, zp, new_foot])
        return new._replace(pending=jnp.zeros((), bool)), row

    return advance, resolve, field, after_step


def _initial_carry(x0, foot0):
    z0 = jnp.concatenate([x0, jnp.zeros(2, x0.dtype)])
    t0 = jnp.zeros((), x0.dtype)
    return _Carry(z0, foot0, t0, t0, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32),
                  jnp.zeros((), bool), jnp.zeros((), bool), z0)


def _log_from_rows(ev: Array, n: int) -> ImpactLog:
    """ImpactLog of packed event rows: event time, x_pre (n), z_post (n+2), new foot (2)."""
    return ImpactLog(time=ev[:, 0], x_pre=ev[:, 1:n + 1], x_post=ev[:, n + 1:2 * n + 1],
                     foot=ev[:, 2 * n + 3:2 * n + 5], value=ev[:, 2 * n + 1],
                     effort=ev[:, 2 * n + 2])


def _compact_log(rows: Array, valid: Array, n: int, cap: int) -> ImpactLog:
    """Gather the valid packed event rows, in order, into the first ``cap`` ImpactLog rows."""
    order = jnp.cumsum(valid) - 1
    idx = jnp.where(valid & (order < cap), order, cap)
    ev = jnp.full((cap + 1, rows.shape[1]), jnp.nan, rows.dtype).at[idx].set(rows)[:cap]
    return _log_from_rows(ev, n)


def n_chunks_for(n_steps: int, options: SimOptions) -> int:
    """Chunks of the outer loop: every step, plus the idle steps each impact may cost
    (at most ``_CHUNK - 1``), for strides no shorter than ``options.min_stride`` seconds."""
    max_impacts = int(math.ceil(n_steps * options.dt / options.min_stride)) + 1
    return -(-n_steps // _CHUNK) + -(-max_impacts * (_CHUNK - 1) // _CHUNK) + 1


def _resolve_if_pending(resolve: Callable, c: _Carry, empty: Array) -> tuple[_Carry, Array]:
    """``resolve(c)`` if ``c.pending``, else ``(c, empty)``: a while_loop of 0 or 1 trips.

    Under ``vmap`` a ``lax.cond`` becomes a select that runs the impact branch for every
    trajectory at every chunk's end; this loop runs it only when some trajectory of the
    batch has an impact pending, and keeps the others' carry, as the select would. A
    ``while_loop`` has no reverse-mode derivative, so only ``early_exit`` rollouts use it.
    """

    # resolve() clears ``pending``: the loop ends after one trip
    return lax.while_loop(lambda state: state[0].pending, lambda state: resolve(state[0]),
                          (c, empty))


def _rollout(params, x0, ground, foot0, goal_x, limits=None, *, walker, policy, n_steps,
             options, reward):
    """The rollout itself (see :func:`rollout`); array arguments first, for ``vmap``.

    ``limits`` (:class:`Limits`) bound an ``early_exit`` rollout (``n_steps`` is then
    unused); otherwise they follow from ``n_steps`` and ``options``."""
    # The loop runs in chunks of _CHUNK steps. A step whose guard crosses zero is not
    # taken at once: the trajectory idles until the end of its chunk, where the impact is
    # located inside that step and resolved. Under vmap a lax.cond runs both branches, so
    # resolving at every step would cost the impact branch (~4 RK4 steps) every step;
    # resolving once per chunk costs it once per _CHUNK steps. Each trajectory keeps its
    # own clock, so the idling changes no result. Only the outer loop stacks outputs.
    n = walker.n_state
    policy, params = prepared_policy(policy, params)
    early_exit = options.early_exit and not options.record
    if limits is None:
        limits = limits_for(n_steps, options)
    advance, resolve, _, _ = _make_step(walker, policy, params, ground, goal_x, reward,
                                        options, limits)
    width = 2 * n + 5

    # Reverse mode: each step is rematerialized (jax.checkpoint), so the backward pass
    # keeps one carry per step and recomputes the step's intermediates, instead of
    # stacking every intermediate of every step (hundreds of small arrays per step for
    # RABBIT's dynamics); measured on the 400-PE RABBIT ring over 2 s: 0.91 s -> 0.53 s
    advance_remat = jax.checkpoint(advance, prevent_cse=False)
    resolve_remat = jax.checkpoint(resolve, prevent_cse=False)

    def inner(c, _):
        c = advance_remat(c)
        return c, ((c.t, c.z[:n], c.foot) if options.record else None)

    def outer(c, _):
        c, dense = lax.scan(inner, c, None, length=_CHUNK)
        empty = jnp.full((width,), jnp.nan, x0.dtype)
        if early_exit:
            c, row = _resolve_if_pending(resolve, c, empty)
        else:
            c, row = lax.cond(c.pending, resolve_remat, lambda c: (c, empty), c)
        return c, (row, ~jnp.isnan(row[0]), dense)

    if early_exit:
        # stop as soon as the trajectory (every trajectory, under vmap) is done
        cap = options.max_impacts

        def body(state):
            c, ev, j = state
            c, (row, valid, _) = outer(c, None)
            slot = jnp.where(valid & (c.n_imp <= cap), c.n_imp - 1, cap)
            return c, ev.at[slot].set(row), j + 1

        ev0 = jnp.full((cap + 1, width), jnp.nan, x0.dtype)
        carry, ev, _ = lax.while_loop(lambda s: (~s[0].done) & (s[2] < limits.n_chunks), body,
                                      (_initial_carry(x0, foot0), ev0, 0))
        log = _log_from_rows(ev[:cap], n)
    else:
        carry, (rows, valid, dense) = lax.scan(outer, _initial_carry(x0, foot0), None,
                                               length=n_chunks_for(n_steps, options))
        log = _compact_log(rows, valid, n, options.max_impacts)
    outcome = jnp.where(carry.done, carry.outcome, base.TOO_SLOW)
    dense_out = None
    if options.record:
        t, xs, feet = (a.reshape((-1,) + a.shape[2:]) for a in dense)
        # in batches: a vmap over every recorded state would hold (states x PEs x n)
        # intermediates of a manifold policy at once (gigabytes for a long walk)
        u = lax.map(lambda x: walker.saturate(policy(params, x)), xs, batch_size=_RECORD_BATCH)
        dense_out = Dense(jnp.concatenate([jnp.zeros(1), t]), jnp.concatenate([x0[None], xs]),
                          jnp.concatenate([foot0[None], feet]),
                          jnp.concatenate([walker.saturate(policy(params, x0))[None], u]))
    return Rollout(outcome, carry.n_imp, carry.t, carry.z[:n], carry.foot, carry.z[n],
                   carry.z[n + 1], x0, foot0, log, dense_out)


_STATIC = ("walker", "policy", "n_steps", "options", "reward")
_rollout_jit = jax.jit(_rollout, static_argnames=_STATIC)


def _batch(params, x0, ground, foot0, goal, limits=None, *, walker, policy, n_steps, options,
           reward, batch_params, batch_ground):
    fn = jax.vmap(
        lambda p, x, gr, f, g: _rollout(p, x, gr, f, g, limits, walker=walker, policy=policy,
                                        n_steps=n_steps, options=options, reward=reward),
        in_axes=(0 if batch_params else None, 0, 0 if batch_ground else None, 0, 0),
    )
    return fn(params, x0, ground, foot0, goal)


_batch_jit = jax.jit(_batch, static_argnames=_STATIC + ("batch_params", "batch_ground"))


def _bucket(size: int, smallest: int) -> int:
    """``size`` rounded up to a power of two, at least ``smallest``: array sizes that let
    rollouts of similar sizes share one compiled program."""
    return max(smallest, 1 << (size - 1).bit_length())


def _prepare(walker, policy, params, x0, ground, seconds, foot0, goal_x, options, reward,
             batch):
    """Arrays (dynamic) and keyword options (static) of a single or batched rollout.

    Rollouts that differ only in their bounds share one compiled program: an
    ``early_exit`` rollout's bounds (its time, impact count and loop length) are arrays
    and its impact log has a power-of-two capacity (at least the default 64 rows; the rows
    past ``max_impacts`` are cut off after the run); every terrain is padded to a power of
    two of breakpoints (at least 16): the same segments and formulas, the last bit at most
    differing (:func:`terrain.pad`)."""
    n_steps = int(math.ceil(seconds / options.dt - 1e-9))
    x0 = jnp.asarray(x0, dtype=jnp.float64)
    ground = terrain_mod.pad(ground, padded_breakpoints(int(ground.xs.shape[-1])))
    limits = None
    if options.early_exit and not options.record:
        limits = limits_for(n_steps, options)
        options = dataclasses.replace(options, stop_after=0, min_stride=SimOptions.min_stride,
                                      max_impacts=_bucket(options.max_impacts, 64))
        n_steps = 0
    static = dict(walker=walker, policy=policy, n_steps=n_steps, options=options, reward=reward)
    if batch is None:
        foot0 = jnp.zeros(2) if foot0 is None else jnp.asarray(foot0, dtype=jnp.float64)
        return _rollout_jit, (params, x0, ground, foot0, jnp.asarray(goal_x, jnp.float64),
                              limits), static
    b = x0.shape[0]
    foot0 = jnp.broadcast_to(jnp.zeros(2) if foot0 is None else jnp.asarray(foot0, jnp.float64),
                             (b, 2))
    goal = jnp.broadcast_to(jnp.asarray(goal_x, jnp.float64), (b,))
    static.update(batch_params=batch[0], batch_ground=batch[1])
    return _batch_jit, (params, x0, ground, foot0, goal, limits), static


def _cut_log(result: Rollout, max_impacts: int, batched: bool) -> Rollout:
    """The rollout with its impact log cut to ``max_impacts`` rows."""
    axis = 1 if batched else 0
    if result.impacts.time.shape[axis] == max_impacts:
        return result
    cut = jax.tree_util.tree_map(lambda a: lax.slice_in_dim(a, 0, max_impacts, axis=axis),
                                 result.impacts)
    return result._replace(impacts=cut)


def rollout(
    walker: base.Walker,
    policy: Policy,
    params: Any,
    x0: Array,
    *,
    ground: terrain_mod.Terrain,
    seconds: float,
    foot0: Array | None = None,
    goal_x: float | Array = math.inf,
    options: SimOptions = SimOptions(),
    reward: Reward | None = None,
) -> Rollout:
    """Simulate one walker from post-impact-like state ``x0`` for ``seconds`` (at most).

    Args:
        walker: the hybrid system (static).
        policy: ``u = policy(params, x)`` (static, hashable).
        params: the policy's parameters (a pytree; differentiable).
        x0: (n,) initial state.
        ground: the terrain.
        seconds: time bound; the run has ``ceil(seconds / dt)`` steps.
        foot0: (2,) initial stance-foot world position (default: the origin).
        goal_x: stop with ``success`` once the stance foot reaches this x.
        options: :class:`SimOptions` (static).
        reward: ``r(walker, x, u)`` integrated into ``Rollout.value`` (static).

    Returns:
        A :class:`Rollout`.
    """
    fn, args, static = _prepare(walker, policy, params, x0, ground, seconds, foot0, goal_x,
                                options, reward, None)
    return _recorded(_cut_log(fn(*args, **static), options.max_impacts, batched=False))


def rollout_batch(
    walker: base.Walker,
    policy: Policy,
    params: Any,
    x0: Array,
    *,
    ground: terrain_mod.Terrain,
    seconds: float,
    foot0: Array | None = None,
    goal_x: float | Array = math.inf,
    options: SimOptions = SimOptions(),
    reward: Reward | None = None,
    batch_params: bool = False,
    batch_ground: bool = False,
    compile_only: bool = False,
    lanes: int | None = None,
) -> Rollout | Callable[[], Rollout]:
    """Batched :func:`rollout` with ``vmap``: x0 is (B, n); ``params`` and ``ground`` are
    batched along their leading axis when ``batch_params`` / ``batch_ground`` say so;
    ``foot0`` (2,) or (B, 2) and ``goal_x`` scalar or (B,).

    With ``compile_only`` the function is compiled ahead of time and a zero-argument
    callable that runs it is returned (to time the simulation without compilation).
    ``lanes``: only the first ``lanes`` rows are trajectories the caller wants; the rest
    pad the batch to the shape of a shared compiled program, and their simulated time is
    not counted (:func:`profiling.record_simulated`).
    """
    fn, args, static = _prepare(walker, policy, params, x0, ground, seconds, foot0, goal_x,
                                options, reward, (batch_params, batch_ground))
    if compile_only:
        compiled = fn.lower(*args, **static).compile()
        return lambda: _recorded(_cut_log(compiled(*args), options.max_impacts, batched=True),
                                 lanes)
    return _recorded(_cut_log(fn(*args, **static), options.max_impacts, batched=True), lanes)


class FirstImpacts(NamedTuple):
    """The first heel strike of one flow on each of several grounds
    (:func:`first_impacts`); arrays have leading axes (states, grounds)."""

    outcome: Array  #: outcome code at the end of the strike's step (``running``: walks on)
    n_impacts: Array  #: 1 where the swing foot struck this ground, else 0
    time: Array  #: strike time (s); NaN where none
    x_post: Array  #: (n,) post-impact state; NaN where none
    foot: Array  #: (2,) new stance foot, world frame; NaN where none
    flow_time: Array  #: simulated time of the shared flow (s), per state


def _first_impacts(params, x0, grounds, foot0, limits, *, walker, policy, options):
    """One flow from ``x0`` and its first strike on each ground of ``grounds`` (G, K).

    Until its first heel strike a trajectory does not depend on the ground: the closed
    loop's flow is the ground's only through the guard and the outcome tests. So the flow
    is integrated once, every ground keeps its own carry (the same steps until its guard
    crosses zero, then idle with the impact pending, or frozen where it fell), and every
    pending impact is resolved at the end, each by :func:`_make_step`'s own ``resolve``
    on its ground: the numbers of one stride per ground, at the cost of one flow."""
    n = walker.n_state
    policy, params = prepared_policy(policy, params)
    field = _augmented_field(walker, policy, params, None)

    def parts(ground):
        return _make_step(walker, policy, params, ground, jnp.inf, None, options, limits)

    c0 = _initial_carry(x0, foot0)
    carries = jax.tree_util.tree_map(
        lambda a: jnp.broadcast_to(a, (grounds.xs.shape[0],) + a.shape), c0)
    after = jax.vmap(lambda g, c, z1: parts(g)[3](c, z1), in_axes=(0, 0, None))

    def inner(state, _):
        z, cs = state
        z1 = rk4(field, z, options.dt)
        return (z1, after(grounds, cs, z1)), None

    def body(state):
        (z, cs), _ = lax.scan(inner, state[:2], None, length=_CHUNK)
        return z, cs, state[2] + 1

    def flowing(state):
        return jnp.any(~state[1].done & ~state[1].pending) & (state[2] < limits.n_chunks)

    _, cs, _ = lax.while_loop(flowing, body, (c0.z, carries, 0))

    def strike(ground, c):
        new, row = parts(ground)[1](c)
        kept = jax.tree_util.tree_map(lambda a, b: jnp.where(c.pending, a, b), new, c)
        return kept, jnp.where(c.pending, row, jnp.nan)

    cs, rows = jax.vmap(strike)(grounds, cs)
    outcome = jnp.where(cs.done, cs.outcome, base.TOO_SLOW)
    return FirstImpacts(outcome, cs.n_imp, rows[:, 0], rows[:, n + 1:2 * n + 1],
                        rows[:, 2 * n + 3:2 * n + 5], jnp.max(cs.t))


@functools.partial(jax.jit, static_argnames=("walker", "policy", "options"))
def _first_impacts_batch(params, x0, grounds, foot0, limits, *, walker, policy, options):
    return jax.vmap(lambda x, g, f: _first_impacts(params, x, g, f, limits, walker=walker,
                                                   policy=policy, options=options))(
        x0, grounds, foot0)


def first_impacts(walker: base.Walker, policy: Policy, params: Any, x0: Array, *,
                  grounds: terrain_mod.Terrain, seconds: float,
                  options: SimOptions = SimOptions(),
                  foot0: Array | None = None, lanes: int | None = None) -> FirstImpacts:
    """The first heel strike from each state of ``x0`` (B, n) on each of its grounds
    (``grounds`` of shape (B, G, K)): the strides of :func:`rollout_batch` with
    ``stop_after=1`` from every (state, ground) pair, for one integrated flow per state
    (the swing does not depend on the ground it will strike, see
    :func:`_first_impacts`). The same numbers to round-off; a meshed chain's rounds
    (every mesh point times every terrain bin) cost one flow per point.

    ``options`` as for an ``early_exit`` rollout (``dt``, ``max_step_time``); the rollout
    ends at the first impact of every ground. ``seconds`` bounds the flow. ``lanes``: as
    for :func:`rollout_batch`, the states past the first ``lanes`` pad the batch.
    """
    n_steps = int(math.ceil(seconds / options.dt - 1e-9))
    limits = limits_for(n_steps, dataclasses.replace(options, stop_after=1))
    options = dataclasses.replace(options, stop_after=0, min_stride=SimOptions.min_stride,
                                  max_impacts=1, record=False, early_exit=True)
    x0 = jnp.asarray(x0, dtype=jnp.float64)
    grounds = terrain_mod.pad(grounds, padded_breakpoints(int(grounds.xs.shape[-1])))
    foot0 = jnp.broadcast_to(jnp.zeros(2) if foot0 is None else jnp.asarray(foot0, jnp.float64),
                             (x0.shape[0], 2))
    res = _first_impacts_batch(params, x0, grounds, foot0, limits, walker=walker,
                               policy=policy, options=options)
    profiling.record_simulated(res.flow_time, lanes)
    return res


def _recorded(result: Rollout, lanes: int | None = None) -> Rollout:
    """``result``, its simulated time counted (:func:`profiling.record_simulated`): of
    its first ``lanes`` rows only, where the rest pad a batch."""
    profiling.record_simulated(result.time, lanes)
    return result


def compiled_rollout(walker: base.Walker, policy: Policy, params: Any, x0: Array, *,
                     ground: terrain_mod.Terrain, seconds: float,
                     options: SimOptions = SimOptions()) -> Callable[[], Rollout]:
    """Compile a single :func:`rollout` ahead of time; returns a callable that runs it."""
    fn, args, static = _prepare(walker, policy, params, x0, ground, seconds, None, math.inf,
                                options, None, None)
    compiled = fn.lower(*args, **static).compile()
    return lambda: _recorded(_cut_log(compiled(*args), options.max_impacts, batched=False))


class Piece(NamedTuple):
    """The end of a rollout piece (:func:`piece_function`): what an environment step needs."""

    outcome: Array
    n_impacts: Array
    time: Array
    x: Array
    foot: Array
    value: Array
    effort: Array
    last_impact: Array  #: time of the piece's last heel strike (NaN if none)


def padded_breakpoints(k: int) -> int:
    """How many breakpoints a rollout pads a terrain of ``k`` to (a power of two, >= 16)."""
    return _bucket(k, 16)


#: the fewest lanes of a padded batch of walks (:func:`padded_lanes`): the few walks of a
#: small run's trials, validation and margin searches then share one program. Running
#: the extra lanes costs milliseconds (a 10 s passive compass walk: 39 ms in 4 lanes,
#: 22 ms in 2), compiling another program seconds.
MIN_LANES = 4


def padded_lanes(k: int) -> int:
    """How many lanes a batch of ``k`` walks is padded to by the callers that pad to share
    compiled programs (a power of two, >= :data:`MIN_LANES`)."""
    return _bucket(k, MIN_LANES)


def pad_ground(ground: terrain_mod.Terrain) -> terrain_mod.Terrain:
    """``ground`` padded as every rollout pads it (:func:`padded_breakpoints`)."""
    return terrain_mod.pad(ground, padded_breakpoints(int(ground.xs.shape[-1])))


@functools.lru_cache(maxsize=64)
def piece_function(walker: base.Walker, policy: Policy, *, seconds: float,
                   options: SimOptions = SimOptions(), reward: Reward | None = None,
                   batched: bool = False) -> Callable[[Any, Array, terrain_mod.Terrain, Array],
                                                      Piece]:
    """One compiled ``(params, x0, ground, foot0) -> Piece``: a rollout of ``seconds``
    continuing from state ``x0`` and stance foot ``foot0`` (an early-exit rollout; the
    same steps as :func:`rollout`), for calling many times at little cost (an
    environment's step). ``ground`` is padded by :func:`pad_ground`. ``batched``: every
    argument has a leading batch axis (``vmap``). The same arguments (hashable) return
    the same function, so that every environment of a walker shares one program."""
    n_steps = int(math.ceil(seconds / options.dt - 1e-9))
    limits = limits_for(n_steps, options)
    opts = dataclasses.replace(options, early_exit=True, record=False, stop_after=0,
                               min_stride=SimOptions.min_stride,
                               max_impacts=_bucket(max(options.max_impacts, 1), 1))

    def one(params, x0, ground, foot0):
        r = _rollout(params, x0, ground, foot0, jnp.asarray(math.inf), limits, walker=walker,
                     policy=policy, n_steps=0, options=opts, reward=reward)
        last = jnp.where(r.n_impacts > 0,
                         r.impacts.time[jnp.clip(r.n_impacts - 1, 0, opts.max_impacts - 1)],
                         jnp.nan)
        return Piece(r.outcome, r.n_impacts, r.time, r.x, r.foot, r.value, r.effort, last)

    return jax.jit(jax.vmap(one) if batched else one)


def outcome_name(code: int | Array) -> str:
    """Name of an outcome code (``RUNNING`` at the end of the time bound is ``success``)."""
    return base.OUTCOME_NAMES[int(code)]


def step_lengths(result: Rollout) -> Array:
    """Horizontal distance between successive stance feet, per logged impact."""
    feet = jnp.concatenate([result.foot0[None], result.impacts.foot])
    return jnp.diff(feet[:, 0])
