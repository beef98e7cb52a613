"""Pathwise policy gradients through impacts (learning/pathwise.py, eqs. 4-7).

On a compass-gait ring over 4 heel strikes on tiled ground (so the guard depends on the
stance foot's position too): the reverse-mode gradient against (Richardson-extrapolated)
finite differences, the paper's forward sensitivities against reverse mode, and the event-time
terms shown to matter -- the state's saltation jump and the value's (r- - r+) tau_G,
with a reward that jumps at every heel strike. The RABBIT checks are slow (minutes of
compilation); they run with ``MANIFOLD_CONTROL_SLOW=1``.
"""

import dataclasses
import os
from typing import ClassVar

import jax.numpy as jnp
import numpy as np
import pytest

from manifold_control import simulate, terrain
from manifold_control.control import manifold
from manifold_control.experiments import checks
from manifold_control.learning import gradcheck, pathwise, rewards
from manifold_control.walkers.compass_gait import CompassGait

DIRECTIONS = 20
SLOW = pytest.mark.skipif(not os.environ.get("MANIFOLD_CONTROL_SLOW"),
                          reason="slow (RABBIT, minutes): set MANIFOLD_CONTROL_SLOW=1")


@dataclasses.dataclass(frozen=True)
class ProgressAndStance:
    """Progress reward plus ``stance_weight * x[0]``.

    The stance angle jumps from about +0.32 to -0.22 rad at every heel strike (the legs
    are relabeled), so the value's jump term ``(r- - r+) tau_G`` is large.
    """

    stance_weight: float = 1.0

    def __call__(self, walker, x, u):
        return rewards.ProgressReward()(walker, x, u) + self.stance_weight * x[0]


def tiled_ground() -> terrain.Terrain:
    """Inclines -0.05, -0.058, -0.045, -0.055, -0.05 with kinks between the footholds
    (the feet land near x = 0.53, 1.05, 1.58, 2.11)."""
    xs = np.array([0.0, 0.3, 0.8, 1.3, 1.85, 2.5])
    inclines = np.array([-0.05, -0.058, -0.045, -0.055, -0.05])
    ys = np.concatenate([[0.0], np.cumsum(np.diff(xs) * np.tan(inclines))])
    return terrain.Terrain(jnp.asarray(xs), jnp.asarray(ys))


def _directional_errors(dirs, fd, grad):
    ad = np.einsum("kabc,abc->k", dirs, np.asarray(grad))
    return np.abs(ad - fd) / np.abs(fd)


def _check(p):
    """Everything the tests assert, computed once per problem."""
    kw = dict(ground=p.ground, seconds=p.seconds, dt=p.dt)
    x0 = jnp.asarray(p.x0)
    base = simulate.rollout(p.walker, manifold.action, p.params, x0, ground=p.ground,
                            seconds=p.seconds, options=simulate.SimOptions(dt=p.dt),
                            reward=p.reward)
    v_rev, g_rev = pathwise.value_and_grad_reverse(p.walker, p.reward, p.params, x0, **kw)
    fwd = {
        (terms, vel): pathwise.forward_sensitivities(p.walker, p.reward, p.params, x0,
                                                     event_terms=terms, velocities=vel, **kw)
        for terms, vel in [("full", "step"), ("full", "field"), ("none", "step"),
                           ("no_value_jump", "step")]
    }
    gains = np.asarray(p.params.gains)
    dirs = gradcheck.random_directions(gains.shape, DIRECTIONS, seed=0)
    fd, impacts = gradcheck.finite_differences(p, dirs,
                                              p.fd_step * max(np.linalg.norm(gains), 1.0))
    return dict(base=base, v_rev=v_rev, g_rev=g_rev, fwd=fwd, dirs=dirs, fd=fd,
                fd_impacts=impacts)


@pytest.fixture(scope="module")
def compass_problem():
    p = checks.compass_problem(n_pe=30, gain_std=0.05, seed=0, incline=-0.05, seconds=3.0)
    return dataclasses.replace(p, reward=ProgressAndStance(), ground=tiled_ground())


@pytest.fixture(scope="module")
def compass(compass_problem):
    return _check(compass_problem)


def test_rollout_crosses_impacts_and_forward_integrator_matches_simulator(compass):
    base, fwd = compass["base"], compass["fwd"][("full", "step")]
    assert simulate.outcome_name(base.outcome) == "success"
    assert int(base.n_impacts) == int(fwd.n_impacts) >= 4
    # the perturbed rollouts of the finite differences cross the same impacts
    assert compass["fd_impacts"] == {int(base.n_impacts)}
    np.testing.assert_allclose(fwd.value, base.value, rtol=1e-12)
    np.testing.assert_allclose(compass["v_rev"], base.value, rtol=1e-14)
    np.testing.assert_allclose(fwd.x, base.x, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(fwd.foot, base.foot, atol=1e-12)


def test_reverse_gradient_matches_finite_differences(compass):
    err = _directional_errors(compass["dirs"], compass["fd"], compass["g_rev"])
    assert err.size == DIRECTIONS
    assert np.max(err) < 1e-5, err


def test_forward_sensitivities_match_reverse(compass):
    g_rev = compass["g_rev"]
    assert gradcheck.relative_difference(compass["fwd"][("full", "step")].grad, g_rev) < 1e-8
    # the literal fields f(x-), f(x+) at the event differ from the discrete rollout's
    # derivative by the integrator's truncation error only
    assert gradcheck.relative_difference(compass["fwd"][("full", "field")].grad, g_rev) < 1e-6
    err = _directional_errors(compass["dirs"], compass["fd"], compass["fwd"][("full", "step")].grad)
    assert np.max(err) < 1e-5


def test_ignoring_the_event_time_gives_a_wrong_gradient(compass):
    none = compass["fwd"][("none", "step")].grad
    assert gradcheck.relative_difference(none, compass["g_rev"]) > 1e-1
    err = _directional_errors(compass["dirs"], compass["fd"], none)
    assert np.median(err) > 1e-3


def test_the_value_jump_at_impacts_is_needed(compass):
    # the state's saltation kept, the value's (r- - r+) tau_G dropped: wrong, because the
    # stance angle in the reward jumps at every heel strike
    novj = compass["fwd"][("no_value_jump", "step")].grad
    assert gradcheck.relative_difference(novj, compass["g_rev"]) > 1e-1
    assert np.median(_directional_errors(compass["dirs"], compass["fd"], novj)) > 1e-3


def test_foot_sensitivity_enters_the_guard_on_tiled_ground(compass, compass_problem):
    # the stance foot moves with the gains, and on tiled ground the guard depends on it
    fwd = compass["fwd"][("full", "step")]
    dfoot = np.asarray(fwd.dfoot_dgains)
    assert np.linalg.norm(dfoot) > 1e-3
    # feet stay on the ground: dy = (local slope) dx for the last foothold (x ~ 2.1)
    slope = np.tan(-0.05)
    np.testing.assert_allclose(dfoot[1], slope * dfoot[0], atol=1e-10)
    assert compass_problem.ground.xs.shape[0] > 2


def test_check_problem_reports_agreement(compass_problem):
    r = gradcheck.check_problem(compass_problem, directions=4, seed=1)
    assert r["n_impacts"] >= 3 and r["fd_impacts_consistent"]
    assert r["rev_vs_fd_max"] < 1e-5 and r["fwd_vs_rev"] < 1e-8
    assert r["event_time_ignored_vs_rev"] > 1e-1
    for key in ("rollout_s", "reverse_s", "forward_s", "fd_estimate_s"):
        assert r["timings"][key] > 0
    assert "passed" in gradcheck.format_report({**r, "model": "compass", "passed": True})


def test_gradient_step_is_the_papers_update():
    rng = np.random.default_rng(3)
    params = manifold.make_params(rng.standard_normal((5, 3)), rng.standard_normal((5, 4, 2)),
                                  np.ones(3), 2.0)
    grad = rng.standard_normal((5, 4, 2))
    new = pathwise.gradient_step(params, grad, eta_fraction=1e-3)
    step = np.asarray(new.gains - params.gains)
    # |step| = 0.1% of |G|, along the gradient; C, M, sigma unchanged
    np.testing.assert_allclose(np.linalg.norm(step), 1e-3 * np.linalg.norm(params.gains),
                               rtol=1e-12)
    np.testing.assert_allclose(step / np.linalg.norm(step), grad / np.linalg.norm(grad),
                               rtol=1e-10, atol=1e-14)
    np.testing.assert_array_equal(new.centers, params.centers)
    np.testing.assert_array_equal(new.scale, params.scale)
    assert pathwise.gradient_step(params, np.zeros_like(grad)) is params
    with pytest.raises(ValueError):
        pathwise.gradient_step(params, grad[:, :, :1])
    with pytest.raises(ValueError):
        pathwise.gradient_step(params, np.full_like(grad, np.nan))


def test_forward_options_are_checked(compass_problem):
    p = compass_problem
    with pytest.raises(ValueError):
        pathwise.forward_sensitivities(p.walker, p.reward, p.params, p.x0, ground=p.ground,
                                       seconds=0.1, event_terms="partial")
    with pytest.raises(ValueError):
        pathwise.forward_sensitivities(p.walker, p.reward, p.params, p.x0, ground=p.ground,
                                       seconds=0.1, velocities="exact")
    with pytest.raises(ValueError):
        pathwise.value_and_grad(p.walker, p.reward, p.params, p.x0, ground=p.ground,
                                seconds=0.1, method="adjoint")


@dataclasses.dataclass(frozen=True)
class HipLimitedCompass(CompassGait):
    """The compass gait with a hip actuator that saturates at 0.013 N m: the test ring's
    torques (0.004 ... 0.024 N m) exceed it about a third of the time."""

    torque_limit: ClassVar[float | None] = 0.013


def test_gradients_through_saturated_torques(compass_problem, compass):
    p = dataclasses.replace(compass_problem, walker=HipLimitedCompass())
    res = _check(p)
    rec = simulate.rollout(p.walker, manifold.action, p.params, jnp.asarray(p.x0),
                           ground=p.ground, seconds=p.seconds,
                           options=simulate.SimOptions(dt=p.dt, record=True))
    u = np.abs(np.asarray(rec.dense.u))
    assert u.max() == pytest.approx(0.013) and 0.1 < np.mean(u >= 0.013 - 1e-15) < 0.6
    assert res["fd_impacts"] == {int(res["base"].n_impacts)}
    assert np.max(_directional_errors(res["dirs"], res["fd"], res["g_rev"])) < 1e-5
    fwd = res["fwd"][("full", "step")].grad
    assert gradcheck.relative_difference(fwd, res["g_rev"]) < 1e-8
    # saturation changes the walk and its gradient
    assert abs(float(res["v_rev"]) - float(compass["v_rev"])) > 1e-6
    assert gradcheck.relative_difference(res["g_rev"], compass["g_rev"]) > 1e-2


@pytest.fixture(scope="module")
def rabbit():
    p = checks.rabbit_problem(n_pe=400, seconds=2.0)
    return p, _check(p)


@SLOW
def test_rabbit_gradients(rabbit):
    # 400 PEs x 11 x 4 = 17,600 gains over 3 heel strikes of the HZD gait's ring
    p, r = rabbit
    assert simulate.outcome_name(r["base"].outcome) == "success"
    assert int(r["base"].n_impacts) >= 3 and r["fd_impacts"] == {int(r["base"].n_impacts)}
    fwd = r["fwd"][("full", "step")].grad
    # Richardson-extrapolated differences of this sharply nonlinear value resolve ~2e-6
    assert np.max(_directional_errors(r["dirs"], r["fd"], fwd)) < p.fd_tolerance
    assert np.max(_directional_errors(r["dirs"], r["fd"], r["g_rev"])) < p.fd_tolerance
    assert gradcheck.relative_difference(fwd, r["g_rev"]) < 1e-8
    assert gradcheck.relative_difference(r["fwd"][("none", "step")].grad, r["g_rev"]) > 1e-1


def test_make_improve_takes_one_gradient_step(compass, compass_problem):
    from manifold_control.control import ring as ring_mod

    p = compass_problem
    ring = ring_mod.Ring(p.params, -0.05, 0, np.asarray(p.x0))
    improve = pathwise.make_improve(p.walker, p.reward, seconds=p.seconds, dt=p.dt,
                                    ground=lambda incline: p.ground)
    gains, report = improve(ring, -0.05, 1)
    step = gains - np.asarray(p.params.gains)
    g = np.asarray(compass["g_rev"])
    np.testing.assert_allclose(step, 1e-3 * np.linalg.norm(p.params.gains) * g / np.linalg.norm(g),
                               rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(report["value"], float(compass["base"].value), rtol=1e-14)
    with pytest.raises(ValueError):
        pathwise.make_improve(p.walker, p.reward, seconds=1.0, method="adjoint")
