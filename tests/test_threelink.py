"""The three-link biped (walkers/threelink.py) and its shipped HZD gait."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import manifold_control  # noqa: F401  (float64 before jax)
from manifold_control import terrain, walkers
from manifold_control.analysis import limit_cycle
from manifold_control.control import hzd
from manifold_control.experiments import threelink_gait
from manifold_control.walkers.threelink import ThreeLink, ThreeLinkParams


@pytest.fixture(scope="module")
def gait():
    return hzd.default_controller(ThreeLink())


def _pre_impact_state() -> jax.Array:
    """A pre-impact state: hip ahead of the stance foot, swing foot ahead on the ground."""
    return jnp.array([np.pi - 0.25 + 0.2, np.pi + 0.25 + 0.2, -0.2, -0.8, 0.3, 0.5])


def test_registered_and_validated():
    walker = walkers.get("threelink")
    assert isinstance(walker, ThreeLink) and walker.n_state == 6 and walker.n_q == 3
    walker.validate()
    with pytest.raises(ValueError, match="m_hip"):
        ThreeLinkParams(m_hip=-1.0).validate()
    coords = hzd.coordinates(walker)
    assert coords.unactuated == 2
    np.testing.assert_array_equal(np.asarray(walker.input_matrix()), coords.h0.T)


def test_energy_is_conserved_in_an_unactuated_swing():
    walker = ThreeLink()

    @jax.jit
    def swing(x):
        def step(z, _):
            h = 1e-3
            f = lambda y: walker.dynamics(y, jnp.zeros(2))  # noqa: E731
            k1 = f(z)
            k2 = f(z + 0.5 * h * k1)
            k3 = f(z + 0.5 * h * k2)
            return z + h / 6 * (k1 + 2 * k2 + 2 * k3 + f(z + h * k3)), None

        return jax.lax.scan(step, x, None, length=200)[0]

    x0 = walker.default_state()
    x1 = swing(x0)
    assert float(jnp.max(jnp.abs(x1 - x0))) > 0.05  # it moved
    e0 = float(walker.energy(x0))
    assert abs(float(walker.energy(x1)) - e0) < 1e-8 * abs(e0)
    np.testing.assert_allclose(
        walker.energy(x0),
        walker.kinetic_energy(x0) + walker.potential_energy(x0),
        rtol=1e-14,
    )
    g_y = walker.gravity * jnp.sum(walker.body_masses() * walker.mass_points(x0[:3])[:, 1])
    np.testing.assert_allclose(walker.potential_energy(x0), g_y, rtol=1e-14)


def test_impact_conserves_angular_momentum_about_the_new_contact():
    walker = ThreeLink()
    x_minus = _pre_impact_state()
    foot = walker.swing_foot(x_minus)
    assert abs(float(foot[1])) < 1e-12 and float(foot[0]) > walker.armed_margin
    x_plus = walker.reset(x_minus)
    before = walker.angular_momentum(x_minus, foot)
    after = walker.angular_momentum(x_plus, jnp.zeros(2))  # the new stance foot
    np.testing.assert_allclose(after, before, rtol=1e-12)
    # relabeled: the old stance foot is the new swing foot, on the ground behind
    np.testing.assert_allclose(walker.swing_foot(x_plus), -foot, atol=1e-12)
    report = walker.impact_report(x_minus)
    assert float(report.impulse[1]) > 0.0


def test_mass_matrix_does_not_depend_on_the_torso_angle():
    """The HZD hypothesis: the unactuated coordinate turns the walker rigidly."""
    walker = ThreeLink()
    q = jnp.array([3.0, 3.3, -0.1])
    np.testing.assert_allclose(
        walker.mass_matrix(q), walker.mass_matrix(q.at[2].set(0.4)), atol=1e-12
    )


def test_shipped_fixed_point_is_a_fixed_point_of_the_stride_map(gait):
    walker, policy, params, x0 = gait
    after, period, step = limit_cycle.stride_map(walker, policy, params, jnp.asarray(x0),
                                                 ground=terrain.slope(0.0))  # fmt: skip
    np.testing.assert_allclose(after, x0, atol=1e-7)
    stored = hzd.load_gait(walker)
    np.testing.assert_allclose(period, stored["period"], rtol=1e-6)
    np.testing.assert_allclose(step[0], stored["step_length"], rtol=1e-6)
    assert stored["stable"] and max(stored["multipliers"]) < 1.0


def test_torque_bound_holds_along_the_gait(gait):
    walker, policy, params, x0 = gait
    assert policy.torque_limit == threelink_gait.TORQUE_LIMIT
    orbit = jax.jit(hzd.zero_dynamics, static_argnums=(0, 2))(policy, params, 20)
    np.testing.assert_allclose(orbit.x[0], x0, atol=1e-5)  # quadrature vs RK4
    assert float(jnp.max(jnp.abs(orbit.u))) <= threelink_gait.TORQUE_LIMIT
    assert np.all(np.asarray(orbit.zeta) > 0.0)
