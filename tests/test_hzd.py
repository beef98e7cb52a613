"""The HZD controller (control/hzd.py) and the shipped RABBIT gait (experiments/rabbit_gait.py,
viz/gait.py).

One recorded three-step walk of the shipped gait (the module fixture ``walk``) is
compiled once and shared by the orbit, constraint, figure and animation tests.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import manifold_control  # noqa: F401  (float64 before jax)
from manifold_control.control import gait_design, hzd
from manifold_control.experiments import rabbit_gait
from manifold_control.viz import gait as gait_viz
from manifold_control.walkers.rabbit import Rabbit

STEPS = 3


@pytest.fixture(scope="module")
def gait():
    return hzd.default_controller(Rabbit())


@pytest.fixture(scope="module")
def walk():
    """Recorded closed loop from the shipped fixed point: (walker, policy, params, rollout)."""
    walker, policy, params, x0 = hzd.default_controller(Rabbit())
    return walker, policy, params, gait_design.walk_steps(policy, params, x0, STEPS)


def _before_end(res):
    """Mask of the dense rows recorded before the rollout ended."""
    return np.asarray(res.dense.t) < float(res.time)


@pytest.fixture(scope="module")
def along(walk):
    """Dense states, torques and outputs (y, ẏ) of the walk."""
    walker, policy, params, res = walk
    keep = _before_end(res)
    xs, us = res.dense.x[keep], res.dense.u[keep]
    lie = jax.jit(jax.vmap(lambda x: hzd.lie_derivatives(walker, params, x)))(xs)
    return xs, us, lie


# --- virtual constraints and feedback ----------------------------------------------------
def test_bezier_end_values_and_slopes(gait):
    alpha = gait[2].alpha
    m = hzd.DEGREE
    db = jax.jacfwd(lambda s: hzd.bezier(alpha, s))
    np.testing.assert_allclose(hzd.bezier(alpha, 0.0), alpha[:, 0], atol=1e-14)
    np.testing.assert_allclose(hzd.bezier(alpha, 1.0), alpha[:, -1], atol=1e-14)
    np.testing.assert_allclose(db(0.0), m * (alpha[:, 1] - alpha[:, 0]), atol=1e-12)
    np.testing.assert_allclose(db(1.0), m * (alpha[:, -1] - alpha[:, -2]), atol=1e-12)


def test_desired_is_c2_at_the_ends_and_holds_the_posture_past_them(gait):
    params = gait[2]
    jet = jax.jit(lambda t: hzd.desired_jet(params, t))
    span = float(params.theta_minus - params.theta_plus)
    for end, out in ((params.theta_plus, -1.0), (params.theta_minus, 1.0)):
        for a, b in zip(jet(end - 1e-12), jet(end + 1e-12), strict=True):
            np.testing.assert_allclose(a, b, atol=1e-6)
        value, first, second = jet(end + out * 10 * hzd.OVERSHOOT * span)
        np.testing.assert_allclose(first, 0.0, atol=1e-6)
        np.testing.assert_allclose(second, 0.0, atol=1e-5)
        far = jet(end + out * 20 * hzd.OVERSHOOT * span)[0]
        np.testing.assert_allclose(value, far, atol=1e-9)


def test_finite_time_feedback_settles_a_double_integrator():
    """ÿ = v from (1, 0) reaches 0 (finite-time law of TAC), with finite derivatives at 0."""
    eps, a = hzd.FINITE_TIME_EPSILON, hzd.FINITE_TIME_A

    def f(z):
        return jnp.stack([z[1], hzd.finite_time_feedback(z[0], z[1], eps, a)])

    def step(z, _):
        h = 1e-4
        k1 = f(z)
        k2 = f(z + 0.5 * h * k1)
        k3 = f(z + 0.5 * h * k2)
        return z + h / 6 * (k1 + 2 * k2 + 2 * k3 + f(z + h * k3)), None

    z, _ = jax.lax.scan(step, jnp.array([1.0, 0.0]), None, length=10000)
    assert float(jnp.max(jnp.abs(z))) < 1e-6
    grad = jax.grad(lambda y: hzd.finite_time_feedback(y, 0.0, eps, a))(0.0)
    assert np.isfinite(float(grad))
    assert float(hzd.pd_feedback(1.0, 0.0, 0.1)) < 0.0 < float(hzd.pd_feedback(-1.0, 0.0, 0.1))


def test_policy_rejects_bad_options():
    with pytest.raises(ValueError, match="feedback"):
        hzd.HZDPolicy(Rabbit(), feedback="bang-bang")
    with pytest.raises(ValueError, match="epsilon"):
        hzd.HZDPolicy(Rabbit(), epsilon=0.0)
    with pytest.raises(ValueError, match="theta_minus"):
        hzd.make_params(np.zeros((4, 7)), 1.0, 0.5)


# --- Lie derivatives ----------------------------------------------------------------------
def test_lie_derivatives_match_central_differences(gait):
    walker, policy, params, x0 = gait
    rng = np.random.default_rng(2003)
    span = float(params.theta_minus - params.theta_plus)
    base = [
        hzd.surface_state(walker, params, params.theta_plus + f * span, jnp.asarray(1.2))
        for f in (0.1, 0.5, 1.1)
    ]  # 1.1: past the step's end, on the Taylor extension
    xs = [np.asarray(b) + rng.normal(0.0, 0.05, 10) for b in base]

    def out(x):
        return hzd.outputs(walker, params, x[:5])

    @jax.jit
    def check(x):
        lie = hzd.lie_derivatives(walker, params, x)
        f = walker.dynamics(x, jnp.zeros(4))
        g = jnp.stack([walker.dynamics(x, e) - f for e in jnp.eye(4)], axis=1)
        e = 1e-6

        def lfh(z):
            return hzd.lie_derivatives(walker, params, z).lfh

        fd_lfh = (out(x + e * f) - out(x - e * f)) / (2 * e)
        fd_lf2h = (lfh(x + e * f) - lfh(x - e * f)) / (2 * e)
        fd_lglfh = jnp.stack(
            [(lfh(x + e * g[:, i]) - lfh(x - e * g[:, i])) / (2 * e) for i in range(4)], axis=1
        )
        return lie, fd_lfh, fd_lf2h, fd_lglfh

    for x in xs:
        lie, fd_lfh, fd_lf2h, fd_lglfh = check(jnp.asarray(x))
        np.testing.assert_allclose(lie.y, out(jnp.asarray(x)), atol=1e-14)
        np.testing.assert_allclose(lie.lfh, fd_lfh, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(lie.lf2h, fd_lf2h, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(lie.lglfh, fd_lglfh, rtol=1e-5, atol=1e-7)


def test_control_law_linearizes_the_outputs(gait):
    """Under the unsaturated law, ÿ = v(y, ẏ)."""
    walker, policy, params, x0 = gait
    x = jnp.asarray(x0) + 0.02 * jnp.arange(10) / 10

    @jax.jit
    def check(x):
        u = policy.unsaturated(params, x)
        lie = hzd.lie_derivatives(walker, params, x)
        return lie.lf2h + lie.lglfh @ u, policy.v(lie.y, lie.lfh)

    ydd, v = check(x)
    np.testing.assert_allclose(ydd, v, rtol=1e-9, atol=1e-9)


# --- hybrid invariance and the zero dynamics -------------------------------------------
def test_complete_alpha_rebuilds_the_shipped_coefficients(gait):
    walker, _, params, _ = gait
    rebuilt = jax.jit(hzd.complete_alpha, static_argnums=0)(walker, hzd.free_coefficients(params))
    np.testing.assert_allclose(rebuilt.alpha, params.alpha, atol=1e-10)
    np.testing.assert_allclose(rebuilt.theta_plus, params.theta_plus, atol=1e-10)
    np.testing.assert_allclose(rebuilt.theta_minus, params.theta_minus, atol=1e-10)


def test_impact_maps_the_zero_dynamics_surface_into_itself(gait):
    """TAC Theorem 4: the end of Z (swing foot on the ground) maps onto the start of Z."""
    walker, _, params, _ = gait

    @jax.jit
    def after_impact():
        x_minus = hzd.surface_state(walker, params, params.theta_minus, jnp.asarray(2.0))
        x_plus = walker.reset(x_minus)
        return walker.swing_foot(x_minus), hzd.lie_derivatives(walker, params, x_plus), x_plus

    foot, lie, x_plus = after_impact()
    assert abs(float(foot[1])) < 1e-12 and float(foot[0]) > 0.2
    np.testing.assert_allclose(lie.y, 0.0, atol=1e-12)
    np.testing.assert_allclose(lie.lfh, 0.0, atol=1e-12)
    np.testing.assert_allclose(hzd.phase(walker, x_plus[:5]), params.theta_plus, atol=1e-12)


def test_zero_dynamics_orbit_agrees_with_the_full_simulator(gait):
    walker, policy, params, x0 = gait
    orbit = jax.jit(hzd.zero_dynamics, static_argnums=(0, 2))(policy, params, 20)
    stored = hzd.load_gait(walker)
    np.testing.assert_allclose(orbit.x[0], x0, atol=1e-5)  # quadrature vs RK4 (dt = 2 ms)
    np.testing.assert_allclose(orbit.time[-1], stored["period"], rtol=1e-5)
    np.testing.assert_allclose(orbit.multiplier, stored["multipliers"][0], rtol=1e-4)
    assert np.all(np.asarray(orbit.zeta) > 0.0)


# --- the shipped gait in the full closed loop ---------------------------------------------
def test_orbit_stays_on_the_zero_dynamics(walk, along):
    """y and ẏ stay ~0 along the periodic orbit and through each heel strike."""
    walker, _, params, res = walk
    _, _, lie = along
    assert int(res.n_impacts) == STEPS
    assert float(jnp.max(jnp.abs(lie.y))) < 1e-7
    assert float(jnp.max(jnp.abs(lie.lfh))) < 1e-6
    post = jax.jit(jax.vmap(lambda x: hzd.lie_derivatives(walker, params, x)))(
        res.impacts.x_post[:STEPS]
    )
    assert float(jnp.max(jnp.abs(post.y))) < 1e-7
    assert float(jnp.max(jnp.abs(post.lfh))) < 1e-6
    np.testing.assert_allclose(
        res.impacts.x_post[:STEPS], jnp.broadcast_to(res.x0, (STEPS, 10)), atol=1e-7
    )


def test_phase_increases_over_each_step(walk, along):
    """θ never falls within a step and drops back by θ⁻ - θ⁺ at each heel strike."""
    walker, _, params, _ = walk
    xs, _, _ = along
    span = float(params.theta_minus - params.theta_plus)
    jumps = np.diff(np.asarray(jax.vmap(lambda x: hzd.phase(walker, x[:5]))(xs)))
    drops = jumps < -0.5 * span
    assert np.all(jumps[~drops] >= 0.0)  # zero while the simulator holds a pending impact
    assert STEPS - 1 <= np.sum(drops) <= STEPS
    np.testing.assert_allclose(jumps[drops], -span, atol=0.05 * span)


def test_orbit_is_stable(walk):
    """Stored |multipliers| < 1, and a perturbed start converges onto the fixed point."""
    walker, _, params, res = walk
    stored = hzd.load_gait(walker)
    assert stored["stable"] and max(stored["multipliers"]) < 1.0
    x_star = np.asarray(res.x0)
    bumped = x_star + np.array([0, 0, 0, 0, 0, 0.1, -0.1, 0.1, 0.1, -0.1])
    perturbed = gait_design.walk_steps(walk[1], params, bumped, STEPS)
    errors = np.abs(np.asarray(perturbed.impacts.x_post[:STEPS]) - x_star).max(axis=1)
    assert np.all(np.diff(errors) < 0.0) and errors[-1] < 0.5 * errors[0]


def test_gait_respects_torque_and_friction_limits(walk, along):
    walker, _, _, res = walk
    xs, us, _ = along
    assert float(jnp.max(jnp.abs(us))) <= rabbit_gait.TORQUE_LIMIT
    forces = jax.jit(jax.vmap(walker.ground_reaction))(xs, us)
    assert float(jnp.min(forces[:, 1])) > 0.0
    assert float(jnp.max(jnp.abs(forces[:, 0] / forces[:, 1]))) <= 0.7
    report = jax.jit(jax.vmap(walker.impact_report))(res.impacts.x_pre[:STEPS])
    assert float(jnp.min(report.impulse[:, 1])) > 0.0
    assert float(jnp.max(report.friction_ratio)) <= 0.7
    assert float(jnp.min(report.lift_velocity)) >= 0.0


def test_gait_report_has_the_contract_keys():
    report = gait_design.gait_report(rabbit_gait.SPEC, Rabbit())
    for key in gait_design.REPORT_KEYS:
        assert key in report
    assert report["stable"] is True
    assert report["multipliers"] == sorted(report["multipliers"], reverse=True)
    assert abs(report["speed"] - rabbit_gait.TARGET_SPEED) < 0.01
    assert report["peak_torque"] <= rabbit_gait.TORQUE_LIMIT
    json.dumps(report)


def test_load_gait_validates(tmp_path):
    bad = tmp_path / "gait.json"
    bad.write_text(json.dumps({"schema_version": 99}))
    with pytest.raises(ValueError, match="schema_version"):
        hzd.load_gait(Rabbit(), bad)


def test_figure_and_gif_are_written(walk, tmp_path):
    png, gif = tmp_path / "gait.png", tmp_path / "gait.gif"
    gait_viz.gait_figure(Rabbit(), png, steps=STEPS)
    gait_viz.gait_gif(Rabbit(), gif, steps=STEPS)
    assert png.stat().st_size > 1000
    assert gif.read_bytes()[:3] == b"GIF"
