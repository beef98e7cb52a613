"""Rings: building from a controller (exact for the zero policy), relocation, the sigma rule."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from manifold_control import simulate
from manifold_control.control import manifold
from manifold_control.control import ring as ring_mod

PHI = -0.05
OPTS = ring_mod.RingOptions(n_pe=30, samples_per_pe=8, settle_strides=30, settle_tol=1e-6)


@pytest.fixture(scope="module")
def passive_ring(compass):
    return ring_mod.build_ring(compass, simulate.ZeroPolicy(1), None, compass.default_state(),
                               incline=PHI, options=OPTS)


def test_zero_policy_ring_is_exact(passive_ring):
    r = passive_ring
    assert r.report["fit_max_abs"] == 0.0
    assert np.all(np.asarray(r.params.gains) == 0.0)
    assert r.params.centers.shape == (30, 4) and r.params.gains.shape == (30, 5, 1)
    # the sigma rule holds on the ring, and is tight
    assert 0.35 < r.report["max_share"] <= 0.4 + 1e-12
    # PEs lie on the recorded stride, from the post-impact to the pre-impact state
    np.testing.assert_allclose(r.params.centers[0], r.cycle.states[0], atol=1e-12)
    np.testing.assert_allclose(r.params.centers[-1], r.cycle.states[-1], atol=1e-12)
    assert r.cycle.convergence < 1e-6
    assert r.cycle.period == pytest.approx(0.72, abs=0.05)


def test_ring_reproduces_a_linear_controller(compass, passive_ring):
    # a small linear hip controller; the ring fitted to it reproduces it on its cycle
    k = jnp.array([0.3, -0.2, 0.05, 0.02])
    lin = _Linear(k, 0.1)
    exact = dataclasses.replace(OPTS, ridge=0.0)
    r = ring_mod.build_ring(compass, lin, None, passive_ring.start_state, incline=PHI,
                            options=exact, scale=np.asarray(passive_ring.params.scale))
    assert r.report["fit_rel_rms"] < 1e-10
    x = jnp.asarray(r.cycle.states[::7])
    u_ring = jax.vmap(lambda s: manifold.action(r.params, s))(x)
    u_lin = jax.vmap(lambda s: lin(None, s))(x)
    np.testing.assert_allclose(u_ring, u_lin, atol=1e-8)


class _Linear:
    def __init__(self, k, u0):
        self.k, self.u0 = k, u0

    def __call__(self, params, x):
        return (self.u0 + self.k @ x)[None]

    def __hash__(self):
        return 7

    def __eq__(self, other):
        return isinstance(other, _Linear)


def test_relocating_an_unchanged_policy_returns_the_same_policy(compass, passive_ring):
    moved = ring_mod.relocate(compass, passive_ring, passive_ring.params.gains, incline=PHI,
                              options=OPTS)
    assert moved.report["relocation_max_abs"] < 1e-6
    assert moved.iteration == passive_ring.iteration + 1
    # same gait: the new centers lie on the same cycle
    np.testing.assert_allclose(moved.cycle.period, passive_ring.cycle.period, atol=1e-6)
    assert float(moved.params.sigma) == float(passive_ring.params.sigma)


def test_relocation_follows_changed_gains(compass, passive_ring):
    # a constant hip torque moves the limit cycle; the relocated ring reproduces the
    # policy u(.; C, G_new) on the new cycle
    gains = np.zeros(passive_ring.params.gains.shape)
    gains[:, 0, 0] = 0.5
    moved = ring_mod.relocate(compass, passive_ring, gains, incline=PHI, options=OPTS)
    assert moved.report["relocation_rel_rms"] < 1e-6
    assert abs(moved.cycle.period - passive_ring.cycle.period) > 1e-3
    u = jax.vmap(lambda s: manifold.action(moved.params, s))(jnp.asarray(moved.cycle.states))
    np.testing.assert_allclose(u, 0.5, atol=1e-6)


def test_a_walker_that_cannot_settle_is_reported(compass, passive_ring):
    with pytest.raises(ring_mod.RingError, match="did not settle"):
        ring_mod.record_cycle(compass, simulate.ZeroPolicy(1), None, compass.default_state(),
                              incline=-0.3, options=OPTS)


def test_taylor_fit_is_exact_for_a_linear_controller(compass, passive_ring):
    # each PE's linear model is the target's first-order expansion, so a linear target
    # is reproduced to round-off everywhere, on and off the cycle
    k = jnp.array([0.3, -0.2, 0.05, 0.02])
    lin = _Linear(k, 0.1)
    taylor = dataclasses.replace(OPTS, fit="taylor")
    r = ring_mod.build_ring(compass, lin, None, passive_ring.start_state, incline=PHI,
                            options=taylor, scale=np.asarray(passive_ring.params.scale))
    assert r.report["fit_method"] == "taylor"
    assert r.report["fit_max_abs"] < 1e-12
    assert r.report["fit_rel_rms_samples"] < 1e-12
    x = jnp.asarray(r.cycle.states[::5]) + 0.05
    u_ring = jax.vmap(lambda s: manifold.action(r.params, s))(x)
    np.testing.assert_allclose(u_ring, jax.vmap(lambda s: lin(None, s))(x), atol=1e-12)


def test_taylor_fit_of_a_nonlinear_controller_is_second_order(compass, passive_ring):
    # a smooth nonlinear target: halving the PE spacing cuts the action error ~4x
    errors = []
    for n_pe in (20, 40):
        opts = dataclasses.replace(OPTS, n_pe=n_pe, fit="taylor")
        r = ring_mod.build_ring(compass, _Sine(), None, passive_ring.start_state, incline=PHI,
                                options=opts, scale=np.asarray(passive_ring.params.scale))
        errors.append(r.report["fit_max_abs"])
    assert errors[1] < errors[0] / 2.5


class _Sine:
    def __call__(self, params, x):
        return (0.2 * jnp.sin(3.0 * x[1]) + 0.1 * x[2] * x[3])[None]

    def __hash__(self):
        return 11

    def __eq__(self, other):
        return isinstance(other, _Sine)


def test_mean_spacing_option_rescales_m(compass, passive_ring):
    opts = dataclasses.replace(OPTS, mean_spacing=0.03)
    r = ring_mod.build_ring(compass, simulate.ZeroPolicy(1), None, passive_ring.start_state,
                            incline=PHI, options=opts)
    assert r.report["mean_spacing"] == pytest.approx(0.03, rel=0.02)
    ratio = np.asarray(r.params.scale) / np.asarray(passive_ring.params.scale)
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-5)  # one global factor
    # the sigma rule is scale-invariant: the same share
    assert r.report["max_share"] == pytest.approx(passive_ring.report["max_share"], abs=1e-6)


def test_a_ring_on_another_incline_keeps_m_sigma_and_spacing(compass, passive_ring):
    # the passive gait on -0.07 is a longer stride: the spacing rule adds PEs for it
    base = passive_ring.params
    r = ring_mod.build_ring(compass, simulate.ZeroPolicy(1), None, passive_ring.start_state,
                            incline=-0.07, scale=np.asarray(base.scale),
                            sigma=float(base.sigma), spacing=ring_mod.manifold_spacing(base),
                            options=OPTS)
    np.testing.assert_array_equal(np.asarray(r.params.scale), np.asarray(base.scale))
    assert float(r.params.sigma) == float(base.sigma)
    assert r.params.centers.shape[0] > base.centers.shape[0]
    assert ring_mod.manifold_spacing(r.params) == pytest.approx(
        ring_mod.manifold_spacing(base), rel=0.05)
    with pytest.raises(ValueError, match="spacing needs the scale"):
        ring_mod.build_ring(compass, simulate.ZeroPolicy(1), None, passive_ring.start_state,
                            incline=PHI, spacing=0.1, options=OPTS)


def test_unknown_fit_method_is_refused():
    with pytest.raises(ValueError, match="ring fit must be one of"):
        ring_mod.RingOptions(fit="magic")


def test_relocation_can_refuse_a_period_doubled_gait(compass, passive_ring):
    # the passive gait period-doubles below about -0.077: on -0.08 successive post-impact
    # states still alternate after 30 strides
    zero = passive_ring.params.gains
    strict = dataclasses.replace(OPTS, max_convergence=1e-3)
    with pytest.raises(ring_mod.RingError, match="not period-one"):
        ring_mod.relocate(compass, passive_ring, zero, incline=-0.08, options=strict)
    loose = ring_mod.relocate(compass, passive_ring, zero, incline=-0.08, options=OPTS)
    assert loose.report["cycle_convergence"] > 1e-2
    settled = ring_mod.relocate(compass, passive_ring, zero, incline=PHI, options=strict)
    assert settled.report["cycle_convergence"] <= 1e-3


def test_verification_refuses_a_relocated_ring_that_falls_on_its_own_incline(
        compass, passive_ring, monkeypatch):
    zero = passive_ring.params.gains
    checked = dataclasses.replace(OPTS, verify=True)
    # a ring that walks is accepted, and verification changes nothing in it
    good = ring_mod.relocate(compass, passive_ring, zero, incline=PHI, options=checked)
    plain = ring_mod.relocate(compass, passive_ring, zero, incline=PHI, options=OPTS)
    np.testing.assert_array_equal(good.params.gains, plain.params.gains)
    # a fit that misses the improved controller (here: a large constant hip torque in
    # place of the zero policy the gait was recorded with) is refused, and only when asked
    fit = ring_mod._fit

    def bad_fit(*args):
        ring = fit(*args)
        gains = np.zeros_like(np.asarray(ring.params.gains))
        gains[:, 0, :] = 50.0
        return dataclasses.replace(ring, params=ring.params._replace(gains=jnp.asarray(gains)))

    monkeypatch.setattr(ring_mod, "_fit", bad_fit)
    with pytest.raises(ring_mod.RingError, match="does not walk its own incline: .* fall"):
        ring_mod.relocate(compass, passive_ring, zero, incline=PHI, options=checked)
    assert ring_mod.relocate(compass, passive_ring, zero, incline=PHI, options=OPTS)
