"""Continuation of the passive gait over inclines: the stable range and how it ends."""

import pytest

from manifold_control import simulate
from manifold_control.analysis import limit_cycle


def test_sweep_finds_the_period_doubling_at_the_downhill_end(compass):
    res = limit_cycle.sweep(compass, simulate.ZeroPolicy(1), None, start_incline=-0.0525,
                            start_guess=compass.default_state(), step=0.01, lower=-0.0925,
                            upper=-0.0325)
    lo, hi = res.stable_range
    assert -0.080 < lo < -0.073  # the passive gait's period doubling, near -0.0766
    assert res.ends["lower"]["how"] == "period_doubling"
    assert res.ends["lower"]["max_multiplier_inside"] < 1.0
    assert res.ends["lower"]["max_multiplier_outside"] > 1.0
    assert res.ends["upper"]["how"] == "end_of_sweep" and hi > -0.035
    # beyond the end, the period-one orbit still exists but is unstable
    beyond = [p for p in res.points if p.incline < lo - 1e-3]
    assert beyond and all(p.cycle is None or not p.cycle.stable for p in beyond)
    data = res.to_json()
    assert data["stable_range"] == [lo, hi] and len(data["sweep"]) == len(res.points)


def test_continuation_reaches_a_distant_incline(compass):
    cyc = limit_cycle.continue_to(compass, simulate.ZeroPolicy(1), None, start_incline=-0.0525,
                                  start_guess=compass.default_state(), incline=-0.03)
    assert cyc.stable and cyc.residual < 1e-10
    # gentler slope: shorter, slower steps
    assert cyc.step_length < 0.53592


class _ConstantHipTorque:
    """``u = [params]``: a constant hip torque (hashable, as policies must be)."""

    def __call__(self, params, x):
        import jax.numpy as jnp

        return jnp.reshape(params, (1,))

    def __hash__(self):
        return hash(type(self))

    def __eq__(self, other):
        return type(other) is type(self)


def test_a_cycles_effort_is_its_torque_squared_times_its_period(compass):
    """One program gives Newton's stride, its Jacobian and its effort: under a constant
    torque tau the effort is tau^2 T, up to the heel strike (not to the end of its RK4
    step, whose rest is integrated after the reset), and the stride and Jacobian are
    those of ``stride_map`` and ``stride_jacobian``."""
    import jax.numpy as jnp
    import numpy as np

    from manifold_control import terrain

    policy, tau, ground = _ConstantHipTorque(), jnp.float64(0.05), terrain.slope(-0.0525)
    cyc = limit_cycle.fixed_point(compass, policy, tau, compass.default_state(), ground=ground)
    assert cyc.residual < 1e-11 and cyc.stable
    assert cyc.effort == pytest.approx(0.05 ** 2 * cyc.period, rel=1e-12)
    (x_post, period, disp, effort), jac = limit_cycle.stride_and_jacobian(
        compass, policy, tau, cyc.fixed_point, ground=ground)
    alone = limit_cycle.stride_map(compass, policy, tau, cyc.fixed_point, ground=ground)
    np.testing.assert_allclose(x_post, alone[0], rtol=0, atol=1e-14)
    assert float(period) == pytest.approx(float(alone[1]), rel=1e-14)
    np.testing.assert_allclose(disp, alone[2], rtol=0, atol=1e-14)
    np.testing.assert_allclose(jac, cyc.jacobian, rtol=0, atol=0)
    np.testing.assert_allclose(
        limit_cycle.stride_jacobian(compass, policy, tau, cyc.fixed_point, ground=ground),
        jac, rtol=0, atol=0)
