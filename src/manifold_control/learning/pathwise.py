"""Exact pathwise policy gradients through impacts (Munos 2006; eqs. 4-7 of Erez & Smart 2007).

The value of a manifold controller (eqs. 1-3, :mod:`manifold_control.control.manifold`)
from a start state ``x0`` is eq. 4, ``V = int_0^T r(x, u) dt`` along the closed-loop
rollout of the one simulator (:func:`manifold_control.simulate.rollout`). Its gradient
with respect to the gains ``G`` of all the PEs (centers ``C``, scale ``M`` and ``sigma``
held fixed) is computed two ways:

* **reverse** (:func:`value_and_grad_reverse`, the default): ``jax.value_and_grad``
  through the simulator. Reverse-mode differentiation of the integrator is the adjoint
  of the sensitivity equations, so its cost does not grow with the number of gains.
  The simulator locates each impact inside its step and makes one differentiable
  Newton correction of the event time, so the adjoint crosses every impact with the
  saltation jump.
* **forward** (:func:`forward_sensitivities`, the paper's way, eqs. 6-7): the
  sensitivities ``z = dx/dG`` (``z(0) = 0``) are integrated along the trajectory,
  together with the state and the value, as one RK4 system on ``[x, V, z, dV/dG]``::

      dz/dt      = (f_x + f_u pi_x) z + f_u du/dG
      d(dV/dG)/dt = (r_x + r_u pi_x) z + r_u du/dG          (eq. 7)

  where ``du_j / dG_ikl = F_ik delta_jl`` with ``F`` the features of eq. 3 (``u`` is
  linear in ``G``, :func:`manifold_control.control.manifold.features`). At each impact
  (guard ``g(x, p) = 0``, ``p`` the stance foot's world position, reset
  ``x+ = Delta(x-)``) the event time's sensitivity is

      tau_G = -(g_x z- + g_p p_G) / (g_x f-)

  and the sensitivities jump as ``z+ = Delta_x z- - (f+ - Delta_x f-) tau_G`` (the
  saltation matrix), the value's sensitivity by ``(r- - r+) tau_G``, and the new stance
  foot's by ``p_G += J_swing (z- + f- tau_G)``. On a constant slope the guard does not
  depend on ``p``; on tiled terrain it does, hence the foot sensitivity.

Which velocities ``f-`` and ``f+`` (``velocities``). The rollout is a fixed-step RK4
solution whose impact step is split into two partial steps of lengths ``tau`` and
``dt - tau``. With ``velocities="step"`` (the default) ``f-`` is the derivative of the
first partial step's RK4 map with respect to its length at ``tau``, and the ``f+
tau_G`` term is applied at the end of the second partial step as that step's own
length derivative; the forward sensitivities are then the exact derivative of the
discrete rollout (they agree with reverse mode to ~1e-10 relative; the simulator's
event time comes from one Newton correction after a Hermite estimate, whose
second-order remainder accounts for the rest). With
``velocities="field"`` they are the closed-loop fields ``f(x-, pi(x-))`` and ``f(x+,
pi(x+))`` at the event, literally as in the formula; the two differ by the
integrator's truncation error (~dt^4).

``event_terms`` switches the event-time terms off, for tests that show they matter:
``"full"`` (correct), ``"no_value_jump"`` (the state's saltation kept, the value's
``(r- - r+) tau_G`` dropped) and ``"none"`` (the event time held fixed: ``z+ = Delta_x
z-``, a wrong gradient).

The forward integrator repeats the simulator's step logic (RK4 step; a downward guard
crossing while :meth:`~manifold_control.walkers.base.Walker.armed` is located inside
the step, here by Newton's method on the re-integrated partial step; reset; rest of the
step; the same outcome tests and freezing), so the two give the same trajectory and
value to round-off; a test checks it. It costs ``O(n^2 P)`` per step for ``P`` gains
(the sensitivity matrix is (n+1, P)), whereas a reverse pass costs a fixed multiple of
the rollout itself (whose dense eq. 3 already costs ``O(P)`` per evaluation); reverse
mode keeps the residuals of every step instead, so its memory grows with the rollout's
length.

:func:`gradient_step` is the paper's update ``G_new = G + eta dG`` (Sec. III-B.2 and
IV-B), :func:`make_improve` wraps gradient and step as a learner for
:func:`manifold_control.learning.shaping.shape`. The per-walker gradient checks against
(Richardson-extrapolated) finite differences are in
:mod:`manifold_control.experiments.checks`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax

from manifold_control import (
    _jax,  # noqa: F401  (float64 before any array is made)
    profiling,
    simulate,
)
from manifold_control import terrain as terrain_mod
from manifold_control.control import manifold
from manifold_control.walkers import base

#: what :func:`forward_sensitivities` keeps of the event-time terms -> (state, value) weights
EVENT_TERMS = {"full": (1.0, 1.0), "no_value_jump": (1.0, 0.0), "none": (0.0, 0.0)}
#: which f- and f+ the jump uses -> weight of the fields at the event (see the module docs)
VELOCITIES = {"step": 0.0, "field": 1.0}
#: Newton iterations locating an impact on the re-integrated partial step (quadratic
#: convergence from the linear interpolation; 5 reach round-off with a wide margin)
_NEWTON_ITERS = 5
#: default RK4 step (s), the simulator's
DEFAULT_DT = simulate.SimOptions().dt


def _options(dt: float) -> simulate.SimOptions:
    return simulate.SimOptions(dt=dt)


def _n_steps(seconds: float, dt: float) -> int:
    # the simulator's own count (simulate._prepare)
    return int(math.ceil(seconds / dt - 1e-9))


# --- value and reverse mode ---------------------------------------------------------------


def value(walker: base.Walker, reward: simulate.Reward, params: manifold.ManifoldParams,
          x0: Any, *, ground: terrain_mod.Terrain, seconds: float,
          dt: float = DEFAULT_DT) -> Array:
    """Eq. 4: ``V = int_0^T r(x, u) dt`` of the manifold controller ``params`` from ``x0``.

    Args:
        walker: the walker (static).
        reward: ``r(walker, x, u)``, hashable (see :mod:`manifold_control.learning.rewards`).
        params: the manifold controller; ``u = manifold.action(params, x)``.
        x0: (n,) start state (post-impact-like), stance foot at the origin.
        ground: the terrain.
        seconds: the horizon T (the rollout ends earlier if the walker falls).
        dt: RK4 step (s).

    Returns:
        () the value.
    """
    return simulate.rollout(walker, manifold.action, params, x0, ground=ground,
                            seconds=seconds, options=_options(dt), reward=reward).value


@partial(jax.jit, static_argnames=("walker", "reward", "seconds", "dt"))
def _reverse(params, x0, ground, *, walker, reward, seconds, dt):
    def v(gains):
        res = simulate.rollout(walker, manifold.action, params._replace(gains=gains), x0,
                               ground=ground, seconds=seconds, options=_options(dt),
                               reward=reward)
        return res.value, (res.n_impacts, res.outcome, res.time)

    (val, aux), grad = jax.value_and_grad(v, has_aux=True)(params.gains)
    return val, grad, aux


def value_and_grad_reverse(walker: base.Walker, reward: simulate.Reward,
                           params: manifold.ManifoldParams, x0: Any, *,
                           ground: terrain_mod.Terrain, seconds: float,
                           dt: float = DEFAULT_DT) -> tuple[Array, Array]:
    """``(V, dV/dG)`` by reverse-mode differentiation of the simulator (eqs. 4, 6).

    Same arguments as :func:`value`. Only ``params.gains`` is differentiated (C, M, sigma
    and the log-priors are fixed). The cost is a small multiple of one rollout, whatever
    the number of gains.

    Accuracy: the simulator corrects a Hermite estimate ``s`` of each event time by one
    differentiable Newton step, so the derivative of the event time carries a relative
    error of the order of ``|tau - s|`` over the time scale of the sensitivities: ~1e-10
    on the compass gait, up to ~1e-3 on a stiff RABBIT ring at dt = 2 ms, where
    :func:`forward_sensitivities` (event located to round-off) is the reference.

    Returns:
        ``(V, grad)``: () value and (N, n+1, m) gradient, shaped like ``params.gains``.
    """
    val, grad, (_, _, end) = _reverse(params, jnp.asarray(x0, jnp.float64), ground,
                                      walker=walker, reward=reward, seconds=float(seconds),
                                      dt=float(dt))
    profiling.record_simulated(end)
    return val, grad


# --- forward sensitivities ----------------------------------------------------------------


class Sensitivities(NamedTuple):
    """Result of :func:`forward_sensitivities` (P = number of gains)."""

    value: Array  #: () V (eq. 4)
    grad: Array  #: (N, n+1, m) dV/dG (eqs. 6-7)
    x: Array  #: (n,) final state
    dx_dgains: Array  #: (n, N, n+1, m) sensitivity z = dx/dG of the final state
    foot: Array  #: (2,) final stance-foot world position
    dfoot_dgains: Array  #: (2, N, n+1, m) its sensitivity
    n_impacts: Array  #: () heel strikes
    outcome: Array  #: () outcome code (base.OUTCOME_NAMES)
    time: Array  #: () time at the end (s)


class _Carry(NamedTuple):
    y: Array  #: (n+1,) [x, V]
    s: Array  #: (n+1, P) d[x, V]/dG
    foot: Array  #: (2,)
    dfoot: Array  #: (2, P)
    t: Array
    t_last: Array  #: time of the last impact
    n_imp: Array
    outcome: Array
    done: Array


def _forward(params, x0, ground, foot0, weights, *, walker, reward, n_steps, dt,
             max_step_time):
    n = walker.n_state
    n_gains = math.prod(params.gains.shape)
    w_state, w_value, w_field = weights[0], weights[1], weights[2]
    # event-time terms are scaled per row: the state rows, then the value row
    ew = jnp.concatenate([jnp.full((n,), w_state), w_value[None]])

    def open_field(y, u):
        x = y[:n]
        return jnp.concatenate([walker.dynamics(x, u), reward(walker, x, u)[None]])

    def field(y):
        return open_field(y, walker.saturate(manifold.action(params, y[:n])))

    def linear_field(state):
        """(y, s) -> (dy/dt, ds/dt): closed loop and its sensitivity equations (eq. 7);
        a saturated torque does not depend on the gains."""
        y, s = state
        x = y[:n]
        command = manifold.action(params, x)
        a = jax.jacfwd(field)(y)  # [f_x + f_u pi_x ; r_x + r_u pi_x], (n+1, n+1)
        # [f_u ; r_u] times d sat(u)/du, (n+1, m)
        bu = jax.jacfwd(lambda v: open_field(y, walker.saturate(v)))(command)
        feats = manifold.features(params, x)  # du_j/dG_ikl = F_ik delta_jl
        b = (bu[:, None, None, :] * feats[None, :, :, None]).reshape(n + 1, n_gains)
        return field(y), a @ s + b

    def g_of(y, foot):
        return simulate.guard(walker, y[:n], foot, ground)

    def partial_step(y0, h):
        """State after an RK4 step of length h from y0, and its derivative in h."""
        return jax.jvp(lambda hh: simulate.rk4(field, y0, hh), (h,), (jnp.ones_like(h),))

    def event_time(y0, y1, foot):
        g0, g1 = g_of(y0, foot), g_of(y1, foot)

        def newton(_, s):
            ys, vs = partial_step(y0, s)
            gs, gds = jax.jvp(lambda yy: g_of(yy, foot), (ys,), (vs,))
            return jnp.clip(s - gs / gds, 0.0, dt)

        return lax.fori_loop(0, _NEWTON_ITERS, newton, jnp.clip(dt * g0 / (g0 - g1), 0.0, dt))

    def plain(c, y1):
        y_new, s_new = simulate.rk4(linear_field, (c.y, c.s), dt)
        return y_new, s_new, c.foot, c.dfoot, c.t_last, c.n_imp

    def impact(c, y1):
        tau = event_time(c.y, y1, c.foot)
        # state and sensitivities at the event, its time held fixed
        y_m, s_m = simulate.rk4(linear_field, (c.y, c.s), tau)
        x_m = y_m[:n]
        f_minus = w_field * field(y_m) + (1.0 - w_field) * partial_step(c.y, tau)[1]
        g_x, g_p = jax.grad(lambda x, p: simulate.guard(walker, x, p, ground),
                            argnums=(0, 1))(x_m, c.foot)
        tau_g = -(g_x @ s_m[:n] + g_p @ c.dfoot) / (g_x @ f_minus[:n])  # (P,)
        # total derivative of [x-, V-]: the event moves with G
        s_pre = s_m + (ew * f_minus)[:, None] * tau_g[None, :]
        x_p = walker.reset(x_m)
        y_p = y_m.at[:n].set(x_p)
        s_p = jnp.concatenate([jax.jacfwd(walker.reset)(x_m) @ s_pre[:n], s_pre[n:]])
        foot_p = c.foot + walker.swing_foot(x_m)
        dfoot_p = c.dfoot + jax.jacfwd(walker.swing_foot)(x_m) @ s_pre[:n]
        # -f+ tau_G: at the event (velocities="field"), or as the length derivative of
        # the rest of the step at its end (velocities="step", exact for the RK4 rollout)
        s_p = s_p - (ew * w_field * field(y_p))[:, None] * tau_g[None, :]
        rest = dt - tau
        y_end, s_end = simulate.rk4(linear_field, (y_p, s_p), rest)
        v_end = partial_step(y_p, rest)[1]
        s_end = s_end - (ew * (1.0 - w_field) * v_end)[:, None] * tau_g[None, :]
        return y_end, s_end, foot_p, dfoot_p, c.t + tau, c.n_imp + 1

    def body(c: _Carry, _):
        y1 = simulate.rk4(field, c.y, dt)
        crossed = ((g_of(c.y, c.foot) > 0) & (g_of(y1, c.foot) <= 0) & walker.armed(y1[:n])
                   & ~c.done)
        y_new, s_new, foot_new, dfoot_new, t_last, n_imp = lax.cond(crossed, impact, plain,
                                                                    c, y1)
        t_new = c.t + dt
        # the simulator's outcome tests (simulate._make_step.checks)
        hip_pos, _ = simulate.hip_world(walker, y_new[:n], foot_new)
        clearance = hip_pos[1] - terrain_mod.height(ground, hip_pos[0])
        code = walker.fall(y_new[:n], clearance)
        code = jnp.where(t_new - t_last > max_step_time, base.NO_IMPACT, code)
        diverged = ~jnp.all(jnp.isfinite(y_new))
        code = jnp.where(diverged, base.DIVERGED, code)
        frozen = c.done | diverged

        def keep(old, new):
            return jnp.where(frozen, old, new)

        return _Carry(
            y=keep(c.y, y_new), s=keep(c.s, s_new), foot=keep(c.foot, foot_new),
            dfoot=keep(c.dfoot, dfoot_new), t=keep(c.t, t_new),
            t_last=jnp.where(c.done, c.t_last, t_last),
            n_imp=jnp.where(c.done, c.n_imp, n_imp),
            outcome=jnp.where(c.done, c.outcome, code),
            done=c.done | (code != base.RUNNING),
        ), None

    zero = jnp.zeros((), x0.dtype)
    c0 = _Carry(jnp.concatenate([x0, zero[None]]), jnp.zeros((n + 1, n_gains), x0.dtype),
                foot0, jnp.zeros((2, n_gains), x0.dtype), zero, zero,
                jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32), jnp.zeros((), bool))
    c, _ = lax.scan(body, c0, None, length=n_steps)
    shape = params.gains.shape
    return Sensitivities(
        value=c.y[n], grad=c.s[n].reshape(shape), x=c.y[:n],
        dx_dgains=c.s[:n].reshape((n,) + shape), foot=c.foot,
        dfoot_dgains=c.dfoot.reshape((2,) + shape), n_impacts=c.n_imp, outcome=c.outcome,
        time=c.t)


_forward_jit = jax.jit(_forward, static_argnames=("walker", "reward", "n_steps", "dt",
                                                   "max_step_time"))


def forward_sensitivities(walker: base.Walker, reward: simulate.Reward,
                          params: manifold.ManifoldParams, x0: Any, *,
                          ground: terrain_mod.Terrain, seconds: float,
                          dt: float = DEFAULT_DT, event_terms: str = "full",
                          velocities: str = "step") -> Sensitivities:
    """Value, gradient and state sensitivities by forward integration (eqs. 6-7).

    Args:
        walker, reward, params, x0, ground, seconds, dt: as in :func:`value`.
        event_terms: ``"full"`` (correct), ``"no_value_jump"`` or ``"none"`` (see the
            module docstring; the last two give wrong gradients on purpose).
        velocities: ``"step"`` (exact derivative of the RK4 rollout) or ``"field"``
            (``f-``, ``f+`` the closed-loop fields at the event, as in the formula).

    Returns:
        :class:`Sensitivities`. Every option runs the same compiled program.
    """
    if event_terms not in EVENT_TERMS:
        raise ValueError(f"event_terms must be one of {tuple(EVENT_TERMS)}, got {event_terms!r}")
    if velocities not in VELOCITIES:
        raise ValueError(f"velocities must be one of {tuple(VELOCITIES)}, got {velocities!r}")
    weights = jnp.array([*EVENT_TERMS[event_terms], VELOCITIES[velocities]])
    res = _forward_jit(params, jnp.asarray(x0, jnp.float64), ground, jnp.zeros(2), weights,
                       walker=walker, reward=reward, n_steps=_n_steps(seconds, dt),
                       dt=float(dt), max_step_time=_options(dt).max_step_time)
    profiling.record_simulated(res.time)
    return res


def value_and_grad_forward(walker: base.Walker, reward: simulate.Reward,
                           params: manifold.ManifoldParams, x0: Any, *,
                           ground: terrain_mod.Terrain, seconds: float,
                           dt: float = DEFAULT_DT, event_terms: str = "full",
                           velocities: str = "step") -> tuple[Array, Array]:
    """``(V, dV/dG)`` from :func:`forward_sensitivities` (same arguments)."""
    res = forward_sensitivities(walker, reward, params, x0, ground=ground, seconds=seconds,
                                dt=dt, event_terms=event_terms, velocities=velocities)
    return res.value, res.grad


#: gradient methods by name; "reverse" is the default (its cost does not grow with the
#: number of gains; "forward" is cheaper for a few hundred gains, e.g. a compass ring)
METHODS = {"reverse": value_and_grad_reverse, "forward": value_and_grad_forward}


def value_and_grad(walker: base.Walker, reward: simulate.Reward,
                   params: manifold.ManifoldParams, x0: Any, *, ground: terrain_mod.Terrain,
                   seconds: float, dt: float = DEFAULT_DT,
                   method: str = "reverse") -> tuple[Array, Array]:
    """``(V, dV/dG)`` by ``method`` (:data:`METHODS`); the arguments of :func:`value`."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {tuple(METHODS)}, got {method!r}")
    return METHODS[method](walker, reward, params, x0, ground=ground, seconds=seconds, dt=dt)


# --- the update ---------------------------------------------------------------------------


def gradient_step(ring_params: manifold.ManifoldParams, grad: Any,
                  eta_fraction: float = 1e-3) -> manifold.ManifoldParams:
    """The paper's update ``G_new = G + eta dG`` with C kept fixed (Sec. III-B.2, IV-B).

    Interpretation of "eta was fixed to 0.1% of |G|": ``dG = grad / |grad|`` is the unit
    (Frobenius norm) ascent direction and ``eta = eta_fraction * |G|``, so the step has
    Frobenius norm ``eta_fraction * |G|`` whatever the gradient's size. With ``G = 0``
    (e.g. a compass ring fitted to the zero policy) or ``grad = 0`` the step is zero.
    Relocating the manifold afterwards is the caller's job
    (:func:`manifold_control.control.ring.relocate`).

    Args:
        ring_params: the controller.
        grad: (N, n+1, m) dV/dG.
        eta_fraction: the step's norm relative to ``|G|``.

    Returns:
        The controller with the new gains (centers, scale, sigma, log-priors unchanged).
    """
    gains = np.asarray(ring_params.gains, dtype=np.float64)
    g = np.asarray(grad, dtype=np.float64)
    if g.shape != gains.shape:
        raise ValueError(f"grad must have the gains' shape {gains.shape}, got {g.shape}")
    g_norm = float(np.linalg.norm(g))
    if g_norm == 0.0 or not math.isfinite(g_norm):
        if not math.isfinite(g_norm):
            raise ValueError("the gradient is not finite")
        return ring_params
    eta = eta_fraction * float(np.linalg.norm(gains))
    return ring_params._replace(gains=jnp.asarray(gains + eta * g / g_norm))


def make_improve(walker: base.Walker, reward: simulate.Reward, *, seconds: float,
                 dt: float = DEFAULT_DT, eta_fraction: float = 1e-3, method: str = "reverse",
                 ground: Callable[[float], terrain_mod.Terrain] = terrain_mod.slope,
                 on_previous_incline: bool = False,
                 probe_step: float | None = None) -> Callable:
    """A learner for :func:`manifold_control.learning.shaping.shape`: one gradient step.

    ``improve(ring, incline, iteration) -> (gains, report)`` estimates dV/dG (eq. 7) from
    the ring's start state on ``ground(incline)`` (default: the constant slope; with
    ``on_previous_incline``, on the ring's own incline, the paper's RABBIT protocol,
    Sec. IV-B) over ``seconds`` with ``method`` (``"reverse"`` or ``"forward"``) and takes
    :func:`gradient_step`. The report holds the value, the gradient's, step's and gains'
    norms, the incline of the estimate and the method; with ``probe_step`` (relative to
    ``max(|G|, 1)``) also the value after the step (from the same start state) and a
    central finite-difference probe ``fd_slope`` of V along the step's direction, which
    should equal ``grad_norm``.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {tuple(METHODS)}, got {method!r}")

    def improve(ring, incline, iteration):
        on = ring.incline if on_previous_incline else incline
        terrain = ground(on)
        val, grad = value_and_grad(walker, reward, ring.params, ring.start_state,
                                   ground=terrain, seconds=seconds, dt=dt, method=method)
        new = gradient_step(ring.params, grad, eta_fraction)
        report = {"value": float(val)}
        if probe_step is not None:
            def v(params):
                return float(value(walker, reward, params, ring.start_state, ground=terrain,
                                   seconds=seconds, dt=dt))

            g = np.asarray(ring.params.gains)
            direction = np.asarray(new.gains) - g
            direction /= max(float(np.linalg.norm(direction)), 1e-300)
            h = probe_step * max(float(np.linalg.norm(g)), 1.0)
            report["value_after_step"] = v(new)
            report["fd_slope"] = (
                v(ring.params._replace(gains=jnp.asarray(g + h * direction)))
                - v(ring.params._replace(gains=jnp.asarray(g - h * direction)))) / (2 * h)
        report |= {"grad_norm": float(jnp.linalg.norm(grad)),
                   "step_norm": float(jnp.linalg.norm(new.gains - ring.params.gains)),
                   "gain_norm": float(jnp.linalg.norm(ring.params.gains)),
                   "gradient_incline": on, "method": method}
        return np.asarray(new.gains), report

    return improve
