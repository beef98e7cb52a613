"""Design of an HZD walking gait for any walker the HZD controller serves.

The gait the HZD controller (:mod:`manifold_control.control.hzd`) realizes is designed
the way Westervelt, Grizzle & Koditschek (IEEE TAC 2003) design RABBIT's: an
optimization of the free Bézier coefficients α_2, ..., α_6 ((n-1) x 5 numbers; α_0,
α_1 and θ± follow from hybrid invariance, :func:`hzd.complete_alpha`) that minimizes

    J = (1 / step length) ∫_step Σ_i u_i² dt          (N² m s)

over the periodic orbit of the hybrid zero dynamics (:func:`hzd.zero_dynamics`, a
quadrature in θ, so each candidate costs one pass over a phase grid and its gradient
comes from automatic differentiation), subject to, at every grid phase and at impact
(the bounds are the fields of a :class:`GaitSpec`):

* a periodic, stable orbit of the zero dynamics: ``δ² ≤ max_multiplier``,
  θ̇ ≥ ``min_theta_dot`` all along the step, and κ = σ/θ̇ kept away from 0 (at least a
  tenth of its value at θ⁺), so that θ̇ stays finite;
* average speed (step length / period) = ``target_speed``;
* |u_i| ≤ ``torque_limit``;
* stance-foot normal force ≥ ``min_normal_force`` and |F_T/F_N| ≤ ``design_friction``;
  at heel strike a positive normal impulse with |I_T/I_N| ≤ ``design_friction`` and the
  old stance foot lifting off;
* swing-foot clearance ≥ ``4 σ (1 - σ) clearance``, σ = (s - s₀)/(1 - s₀) over the
  phases s₀ < s < 1 (s₀ = ``clearance_from``; 0 for a walker with knees, later for
  straight legs, whose swing foot must touch the ground where it passes the stance
  foot), arriving downward at least at ``min_strike_speed``;
* the walker's own posture limits (``posture``, e.g. knees never hyperextended).

Besides its HZD declarations, the walker provides ``ground_reaction(x, u)`` ((2,)
[tangential, normal] force on the stance foot, N) and ``impact_report(x)`` (with
``impulse`` (2,) [tangential, normal], N s, and ``lift_velocity``, m/s) on flat ground.

The optimizer is SciPy's SLSQP with exact gradients (:func:`optimize_free`), started
from the spec's hand-made posture sequence perturbed by a seeded normal draw; the result
is verified with the full simulator (:func:`manifold_control.analysis.limit_cycle.fixed_point`
on the closed loop, :func:`measure_gait`) and written as a gait file
(:func:`design_gait`, read back by :func:`hzd.default_controller`).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

from manifold_control import simulate, terrain
from manifold_control.analysis import limit_cycle
from manifold_control.control import hzd

#: the keys of a gait report (the command-line contract) ...
REPORT_KEYS = ("speed", "step_length", "period", "cost", "multipliers", "peak_torque", "stable")
#: ... and the extra ones :func:`measure_gait` reports
EXTRA_KEYS = (
    "friction_ratio_max",
    "normal_force_min",
    "impact_friction_ratio",
    "impact_normal_impulse",
    "lift_velocity",
    "clearance_min",
    "zero_dynamics_multiplier",
    "fixed_point",
)
#: the design criterion, as stored in a gait file
CRITERION = "J = (1/step length) * integral of sum u_i^2 dt over a step"


@dataclass(frozen=True)
class GaitSpec:
    """What a walker's gait design asks for (units: m, s, N, N m, rad).

    Attributes:
        model: the walker's description stored in the gait file.
        start: ``start(walker) -> (n-1, M-1)``: the hand-made free coefficients the
            optimizer starts from (perturbed by ``start_noise``).
        target_speed: average walking speed (m/s), an equality constraint.
        torque_limit: bound on every torque along the step (N m).
        force_scale: scale of the force constraints (N), the walker's weight.
        max_multiplier: bound on the zero dynamics' multiplier δ².
        min_theta_dot: lowest phase rate along the step (rad/s).
        design_friction: friction ratio the design allows.
        min_normal_force: lowest stance-foot normal force (N).
        clearance: swing-foot clearance (m); the bound is 4 σ (1 - σ) times this,
            σ = (s - s₀)/(1 - s₀) for s₀ < s < 1.
        clearance_from: s₀, the phase from which the clearance bound holds.
        min_strike_speed: lowest downward speed of the swing foot at heel strike (m/s).
        posture: ``posture(q) -> (k,)`` of the orbit's configurations q (K, n): the
            walker's own constraints, each ≥ 0 where met; ``None`` for none.
        nodes: Simpson double intervals of the phase grid (2 nodes + 1 phases).
        start_noise: scale of the seeded perturbation of ``start`` (rad).
        cost_scale: factor bringing J to O(1) for the optimizer.
        step_seconds: longest step (s) of the verifying walks.
    """

    model: str
    start: Callable[[Any], np.ndarray]
    target_speed: float
    torque_limit: float
    force_scale: float
    max_multiplier: float = 0.8
    min_theta_dot: float = 0.3
    design_friction: float = 0.6
    min_normal_force: float = 50.0
    clearance: float = 0.04
    clearance_from: float = 0.0
    min_strike_speed: float = 0.05
    posture: Callable[[jax.Array], jax.Array] | None = None
    nodes: int = 40
    start_noise: float = 0.02
    cost_scale: float = 1.0e-3
    step_seconds: float = 1.5


# --- the design problem -----------------------------------------------------------------
def _foot_motion(walker: Any, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Swing-foot position and velocity; x (2n,) -> ((2,), (2,))."""
    n = x.shape[0] // 2
    return jax.jvp(lambda q: walker.swing_foot(jnp.concatenate([q, x[n:]])), (x[:n],), (x[n:],))


def _clearance_rows(spec: GaitSpec, heights: jax.Array, s: jax.Array) -> jax.Array:
    """Scaled clearance constraints of the swing foot's heights at the inner phases s."""
    s0 = spec.clearance_from
    if s0 > 0.0:
        keep = np.nonzero(np.linspace(0.0, 1.0, s.shape[0] + 2)[1:-1] > s0)[0]
        heights, s = heights[keep], (s[keep] - s0) / (1.0 - s0)
    return (heights - 4.0 * spec.clearance * s * (1.0 - s)) / spec.clearance


def _problem(spec: GaitSpec, policy: hzd.HZDPolicy, free: jax.Array, n: int):
    """Cost J, speed and the scaled inequality constraints (≥ 0) of free coefficients."""
    walker = policy.walker
    rows = len(hzd.coordinates(walker).actuated)
    params = hzd.complete_alpha(walker, free.reshape(rows, hzd.DEGREE - 1))
    orbit = hzd.zero_dynamics(policy, params, n)
    step = walker.swing_foot(orbit.x[-1])[0]
    period = orbit.time[-1]
    cost = orbit.effort[-1] / step
    weight = spec.force_scale
    forces = jax.vmap(walker.ground_reaction)(orbit.x, orbit.u)
    tangential, normal = forces[:, 0], forces[:, 1]
    feet, foot_velocity = jax.vmap(lambda x: _foot_motion(walker, x))(orbit.x)
    s = jnp.linspace(0.0, 1.0, orbit.theta.shape[0])
    x_minus = orbit.x[-1]
    impact = walker.impact_report(x_minus)
    impulse_t, impulse_n = impact.impulse
    limit, friction = spec.torque_limit, spec.design_friction
    parts = [
        jnp.atleast_1d((spec.max_multiplier - orbit.multiplier) / spec.max_multiplier),
        (2.0 * orbit.zeta - (spec.min_theta_dot * orbit.kappa) ** 2) / (orbit.kappa[0] ** 2),
        -orbit.kappa / jnp.abs(orbit.kappa[0]) - 0.1,
        (limit - orbit.u.reshape(-1)) / limit,
        (limit + orbit.u.reshape(-1)) / limit,
        (normal - spec.min_normal_force) / weight,
        (friction * normal - tangential) / weight,
        (friction * normal + tangential) / weight,
        jnp.stack(
            [
                impulse_n,
                friction * impulse_n - impulse_t,
                friction * impulse_n + impulse_t,
            ]
        )
        / (weight * 0.1),
        jnp.atleast_1d(impact.lift_velocity),
        jnp.atleast_1d(-foot_velocity[-1, 1] - spec.min_strike_speed),
        _clearance_rows(spec, feet[1:-1, 1], s[1:-1]),
    ]
    if spec.posture is not None:
        parts.append(jnp.reshape(spec.posture(orbit.x[:, : walker.n_state // 2]), (-1,)))
    return cost, step / period, jnp.concatenate(parts)


def _compiled_problem(spec: GaitSpec, policy: hzd.HZDPolicy, n: int):
    """Jitted value and forward-mode Jacobian of :func:`_problem` in the free coefficients."""

    def flat(z):
        cost, speed, ineq = _problem(spec, policy, z, n)
        return jnp.concatenate([jnp.stack([cost, speed]), ineq])

    return jax.jit(flat), jax.jit(jax.jacfwd(flat))


def _slsqp(
    objective,
    gradient,
    evaluate,
    start: np.ndarray,
    maxiter: int,
    target_speed: float,
    rows: slice | None = None,
):
    """SLSQP under the speed target (equality) and the inequality constraints (ineq rows
    ``rows`` only, without the speed target, when given)."""
    if rows is None:
        constraints = [
            {
                "type": "eq",
                "fun": lambda z: evaluate(z)[0][1:2] - target_speed,
                "jac": lambda z: evaluate(z)[1][1:2],
            },
            {
                "type": "ineq",
                "fun": lambda z: evaluate(z)[0][2:],
                "jac": lambda z: evaluate(z)[1][2:],
            },
        ]
    else:
        constraints = [
            {
                "type": "ineq",
                "fun": lambda z: evaluate(z)[0][2:][rows],
                "jac": lambda z: evaluate(z)[1][2:][rows],
            }
        ]
    return scipy.optimize.minimize(
        objective,
        start,
        jac=gradient,
        method="SLSQP",
        constraints=constraints,
        options={"maxiter": maxiter, "ftol": 1e-10},
    )


def optimize_free(
    spec: GaitSpec,
    policy: hzd.HZDPolicy,
    start: np.ndarray,
    *,
    maxiter: int = 200,
) -> tuple[np.ndarray, list[scipy.optimize.OptimizeResult]]:
    """Free coefficients (n-1, M-1) minimizing J under the spec's constraints, from ``start``.

    Three SLSQP runs, each from the last one's end: the point nearest ``start`` (objective
    ``|z - start|²``) whose zero dynamics do not stall (the θ̇ and κ rows alone; where
    they stall the step's time, J and the torques are meaningless), then the nearest
    point meeting every constraint, then the minimum of J. Returns the coefficients and
    the three optimizer results.
    """
    n = spec.nodes
    value, jacobian = _compiled_problem(spec, policy, n)
    cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def evaluate(z):
        key = np.asarray(z, dtype=float).tobytes()
        if key not in cache:
            zz = jnp.asarray(z, dtype=jnp.float64)
            cache.clear()
            cache[key] = (np.asarray(value(zz)), np.asarray(jacobian(zz)))
        return cache[key]

    shape = np.shape(start)
    z0 = np.asarray(start, dtype=float).reshape(-1)

    def distance(z):
        return float(np.sum((z - z0) ** 2))

    def distance_gradient(z):
        return 2.0 * (z - z0)

    speed = spec.target_speed
    moving = _slsqp(
        distance, distance_gradient, evaluate, z0, maxiter, speed,
        rows=slice(1, 1 + 2 * (2 * n + 1)),
    )  # fmt: skip
    feasible = _slsqp(distance, distance_gradient, evaluate, moving.x, maxiter, speed)
    scale = spec.cost_scale
    optimal = _slsqp(
        lambda z: scale * evaluate(z)[0][0],
        lambda z: scale * evaluate(z)[1][0],
        evaluate,
        feasible.x,
        maxiter,
        speed,
    )
    return optimal.x.reshape(shape), [moving, feasible, optimal]


# --- measuring a gait with the full simulator -------------------------------------------
def walk_steps(
    policy: hzd.HZDPolicy, params: hzd.HZDParams, x0: Any, steps: int, step_seconds: float = 1.5
) -> simulate.Rollout:
    """Recorded closed loop of ``steps`` steps (at most ``step_seconds`` each) on flat ground."""
    options = simulate.SimOptions(stop_after=steps, record=True)
    return simulate.rollout(
        policy.walker,
        policy,
        params,
        jnp.asarray(x0, jnp.float64),
        ground=terrain.slope(0.0),
        seconds=step_seconds * steps,
        options=options,
    )


def measure_gait(
    policy: hzd.HZDPolicy,
    params: hzd.HZDParams,
    guess: Any,
    *,
    nodes: int = 40,
    step_seconds: float = 1.5,
) -> dict:
    """The gait's numbers from the full simulator (RK4, dt = 2 ms, impacts located).

    The fixed point and multipliers come from Newton's method on the stride map
    (:func:`limit_cycle.fixed_point`, from ``guess``); J, torques and ground forces from
    one recorded step from the fixed point. The keys of :data:`REPORT_KEYS` first
    (``speed`` m/s, ``step_length`` m, ``period`` s, ``cost`` J in N² m s,
    ``multipliers`` the |Floquet multipliers| largest first, ``peak_torque`` N m,
    ``stable``), then ``friction_ratio_max``, ``normal_force_min`` (N),
    ``impact_friction_ratio``, ``impact_normal_impulse`` (N s), ``lift_velocity`` (m/s),
    ``clearance_min`` (m, mid-step half), ``zero_dynamics_multiplier`` (δ², on a grid of
    ``nodes`` double intervals) and ``fixed_point``.
    """
    walker = policy.walker
    n_q = walker.n_state // 2
    cycle = limit_cycle.fixed_point(walker, policy, params, guess, ground=terrain.slope(0.0))
    res = walk_steps(policy, params, cycle.fixed_point, 1, step_seconds)
    t_impact = float(res.impacts.time[0])
    keep = np.asarray(res.dense.t) < t_impact
    xs = res.dense.x[keep]
    us = res.dense.u[keep]
    forces = np.asarray(jax.vmap(walker.ground_reaction)(xs, us))
    impact = walker.impact_report(res.impacts.x_pre[0])
    feet = np.asarray(jax.vmap(walker.swing_foot)(xs))
    s = np.asarray(
        jax.vmap(lambda x: hzd.normalized_phase(params, hzd.phase(walker, x[:n_q])))(xs)
    )
    middle = (s > 0.25) & (s < 0.75)
    orbit = hzd.zero_dynamics(policy, params, nodes)
    return {
        "speed": cycle.speed,
        "step_length": cycle.step_length,
        "period": cycle.period,
        "cost": float(res.impacts.effort[0]) / cycle.step_length,
        "multipliers": [float(abs(m)) for m in cycle.multipliers],
        "peak_torque": float(np.max(np.abs(np.asarray(us)))),
        "stable": cycle.stable,
        "friction_ratio_max": float(np.max(np.abs(forces[:, 0] / forces[:, 1]))),
        "normal_force_min": float(np.min(forces[:, 1])),
        "impact_friction_ratio": float(impact.friction_ratio),
        "impact_normal_impulse": float(impact.impulse[1]),
        "lift_velocity": float(impact.lift_velocity),
        "clearance_min": float(np.min(feet[middle, 1])),
        "zero_dynamics_multiplier": float(orbit.multiplier),
        "fixed_point": [float(v) for v in cycle.fixed_point],
    }


def gait_report(spec: GaitSpec, walker: Any, path: Any = None, *, measure: bool = False) -> dict:
    """A gait file's numbers (default: the walker's shipped gait): the keys of
    :data:`REPORT_KEYS`, then :data:`EXTRA_KEYS` (:func:`measure_gait`).

    Args:
        spec: the walker's gait spec (its verifying settings).
        walker: the walker.
        path: a gait file (default: the walker's shipped one, :func:`hzd.gait_path`).
        measure: re-measure with the full simulator (tens of seconds) instead of reading
            the numbers stored in the file.
    """
    data = hzd.load_gait(walker, path)
    if measure:
        _, policy, params, x0 = hzd.default_controller(walker, path)
        return measure_gait(
            policy, params, x0, nodes=spec.nodes, step_seconds=spec.step_seconds
        )
    return {key: data[key] for key in (*REPORT_KEYS, *EXTRA_KEYS)}


def design_gait(
    spec: GaitSpec,
    policy: hzd.HZDPolicy,
    seed: int = 0,
    maxiter: int = 200,
    *,
    path: str | os.PathLike | None = None,
) -> dict:
    """Run the gait design for ``policy``'s walker and verify it with the full simulator.

    Args:
        spec: what the design asks for.
        policy: the controller whose walker walks the gait and whose options are stored.
        seed: seeds the perturbation (scale ``spec.start_noise``) of the hand-made start.
        maxiter: SLSQP iterations.
        path: where to write the gait file (``None``: do not write).

    Returns:
        The gait file's contents: schema_version, model, alpha, theta_plus, theta_minus,
        controller, design (the optimizer's settings and exit), and the numbers of
        :func:`measure_gait`.
    """
    rng = np.random.default_rng(seed)
    hand_made = np.asarray(spec.start(policy.walker), dtype=float)
    start = hand_made + spec.start_noise * rng.standard_normal(hand_made.shape)
    free, runs = optimize_free(spec, policy, start, maxiter=maxiter)
    params = hzd.complete_alpha(policy.walker, jnp.asarray(free))
    orbit = hzd.zero_dynamics(policy, params, spec.nodes)
    data = {
        "schema_version": hzd.SCHEMA_VERSION,
        "model": spec.model,
        "alpha": np.asarray(params.alpha).tolist(),
        "theta_plus": float(params.theta_plus),
        "theta_minus": float(params.theta_minus),
        "controller": hzd.policy_to_json(policy),
        "design": {
            "seed": seed,
            "maxiter": maxiter,
            "iterations": [int(r.nit) for r in runs],
            "success": bool(runs[-1].success),
            "message": str(runs[-1].message),
            "target_speed": spec.target_speed,
            "max_multiplier": spec.max_multiplier,
            "design_friction": spec.design_friction,
            "min_normal_force": spec.min_normal_force,
            "clearance": spec.clearance,
            "nodes": 2 * spec.nodes + 1,
            "criterion": CRITERION,
        },
    }
    data.update(
        measure_gait(policy, params, orbit.x[0], nodes=spec.nodes, step_seconds=spec.step_seconds)
    )
    if path is not None:
        terrain.write_json_atomic(path, data)
    return data
