"""The simulator: impact location, differentiability through impacts, batching, outcomes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from manifold_control import simulate, terrain
from manifold_control.walkers import base

PHI = -0.0525
ZERO = simulate.ZeroPolicy(1)


def _run(walker, x0, seconds=3.0, ground=None, **kw):
    return simulate.rollout(
        walker, ZERO, None, x0, ground=ground or terrain.slope(PHI), seconds=seconds, **kw
    )


def test_impact_is_located_inside_the_step(compass):
    x0 = compass.default_state()
    res = _run(compass, x0, options=simulate.SimOptions(dt=2e-3))
    n = int(res.n_impacts)
    assert n >= 3
    ground = terrain.slope(PHI)
    feet = np.concatenate([np.zeros((1, 2)), np.asarray(res.impacts.foot[:n])])
    for k in range(n):
        g = simulate.guard(compass, res.impacts.x_pre[k], jnp.asarray(feet[k]), ground)
        # the foot falls at ~0.5 m/s: 1e-11 m is ~2e-11 s of event-time error
        assert abs(float(g)) < 1e-11
    # the impact times do not depend on where the step grid falls (to integration error)
    fine = _run(compass, x0, options=simulate.SimOptions(dt=1e-3))
    np.testing.assert_allclose(res.impacts.time[:n], fine.impacts.time[:n], atol=1e-10)
    # and not on "the step after the crossing": dt-sized errors would be ~1e-3
    t = np.asarray(res.impacts.time[:n])
    assert np.all(np.abs(t / 2e-3 - np.round(t / 2e-3)) > 1e-6)


def _final_state(walker, seconds):
    def f(x0):
        res = simulate.rollout(walker, ZERO, None, x0, ground=terrain.slope(PHI), seconds=seconds)
        return res.x, res.n_impacts

    return f


def test_gradients_through_impacts_match_finite_differences(compass):
    # 3 impacts: forward mode, reverse mode and central differences agree
    x0 = compass.default_state() + jnp.array([0.002, -0.002, 0.01, -0.01])
    seconds = 2.3
    f = _final_state(compass, seconds)
    assert int(f(x0)[1]) == 3

    def g(x):
        return f(x)[0]

    jf = np.asarray(jax.jacfwd(g)(x0))
    jr = np.asarray(jax.jacrev(g)(x0))
    np.testing.assert_allclose(jf, jr, rtol=1e-9, atol=1e-9)
    h = 1e-6
    fd = np.stack(
        [(np.asarray(g(x0 + h * e)) - np.asarray(g(x0 - h * e))) / (2 * h) for e in np.eye(4)],
        axis=1,
    )
    assert np.linalg.norm(jf - fd) / np.linalg.norm(fd) < 1e-6


def test_ignoring_the_event_time_gives_a_wrong_jacobian(compass):
    # The derivative of the state after one impact differs from plain "differentiate
    # through the reset, hold the event time fixed" (Delta_x): the saltation term matters.
    x0 = compass.default_state()

    def post(x):
        return simulate.rollout(
            compass,
            ZERO,
            None,
            x,
            ground=terrain.slope(PHI),
            seconds=1.0,
            options=simulate.SimOptions(stop_after=1),
        ).impacts.x_pre[0]

    x_pre = post(x0)
    delta_x = np.asarray(jax.jacfwd(compass.reset)(x_pre))
    jac_pre = np.asarray(jax.jacfwd(post)(x0))
    # with event-time sensitivity the pre-impact Jacobian is singular along the flow only
    # after projecting onto the guard: g_x * dx_pre = 0 for every direction
    ground = terrain.slope(PHI)
    gx = np.asarray(jax.grad(lambda x: simulate.guard(compass, x, jnp.zeros(2), ground))(x_pre))
    np.testing.assert_allclose(gx @ jac_pre, 0.0, atol=1e-9)
    assert np.linalg.matrix_rank(delta_x) == 4  # the reset alone is not projected


def test_batch_equals_single(compass):
    rng = np.random.default_rng(1)
    x0 = np.asarray(compass.default_state()) + 1e-3 * rng.standard_normal((3, 4))
    batch = simulate.rollout_batch(compass, ZERO, None, x0, ground=terrain.slope(PHI), seconds=2.0)
    for i in range(3):
        one = _run(compass, x0[i], seconds=2.0)
        np.testing.assert_allclose(batch.x[i], one.x, rtol=1e-12, atol=1e-12)
        assert int(batch.n_impacts[i]) == int(one.n_impacts)


def test_batch_over_terrains(compass):
    grounds = terrain.stack([terrain.slope(-0.05), terrain.slope(-0.06)])
    x0 = jnp.stack([compass.default_state()] * 2)
    res = simulate.rollout_batch(
        compass, ZERO, None, x0, ground=grounds, seconds=2.0, batch_ground=True
    )
    one = _run(compass, x0[1], seconds=2.0, ground=terrain.slope(-0.06))
    np.testing.assert_allclose(res.x[1], one.x, atol=1e-12)
    assert not np.allclose(res.x[0], res.x[1])


def test_same_input_same_rollout(compass):
    a = _run(compass, compass.default_state())
    b = _run(compass, compass.default_state())
    assert np.array_equal(np.asarray(a.x), np.asarray(b.x))


def test_outcomes_are_named(compass):
    # steep slope: the passive walker falls
    steep = _run(compass, compass.default_state(), seconds=10.0, ground=terrain.slope(-0.3))
    assert simulate.outcome_name(steep.outcome) in ("fall", "backwards")
    # pushed backwards
    back = _run(compass, jnp.array([-0.2, 0.3, -0.5, 0.0]))
    assert simulate.outcome_name(back.outcome) == "backwards"
    # balanced upright at rest: no heel strike ever
    still = _run(compass, jnp.zeros(4), seconds=5.0, options=simulate.SimOptions(max_step_time=1.0))
    assert simulate.outcome_name(still.outcome) == "no_impact"
    # a policy that returns NaN
    nan_policy = _NanPolicy()
    div = simulate.rollout(
        compass, nan_policy, None, compass.default_state(), ground=terrain.slope(PHI), seconds=1.0
    )
    assert simulate.outcome_name(div.outcome) == "diverged"
    ok = _run(compass, compass.default_state(), seconds=3.0)
    assert simulate.outcome_name(ok.outcome) == "success"
    assert float(ok.time) == pytest.approx(3.0, abs=1e-9)


class _NanPolicy:
    def __call__(self, params, x):
        return jnp.full((1,), jnp.nan)

    def __hash__(self):
        return 1

    def __eq__(self, other):
        return isinstance(other, _NanPolicy)


def test_stop_conditions_and_records(compass):
    res = _run(
        compass,
        compass.default_state(),
        seconds=10.0,
        options=simulate.SimOptions(stop_after=4, record=True),
    )
    assert int(res.n_impacts) == 4 and simulate.outcome_name(res.outcome) == "success"
    steps = np.asarray(simulate.step_lengths(res))[:4]
    np.testing.assert_allclose(steps, 0.53592 * np.cos(PHI), atol=2e-3)
    # dense rows: time is non-decreasing, the stance foot follows the impacts
    t = np.asarray(res.dense.t)
    assert np.all(np.diff(t) >= -1e-15)
    last = t <= float(res.time)
    np.testing.assert_allclose(np.asarray(res.dense.foot)[last][-1], res.foot, atol=1e-12)
    goal = _run(compass, compass.default_state(), seconds=10.0, goal_x=1.2)
    assert simulate.outcome_name(goal.outcome) == "success" and float(goal.foot[0]) >= 1.2
    assert int(goal.n_impacts) == 3


def test_value_integral(compass):
    # the value integrates the reward along the RK4 solution, across impacts
    def reward(walker, x, u):
        return walker.hip(x)[1][0]  # forward hip velocity: the value is the distance

    res = simulate.rollout(
        compass,
        ZERO,
        None,
        compass.default_state(),
        ground=terrain.slope(PHI),
        seconds=2.0,
        reward=reward,
    )
    hip0 = compass.hip(res.x0)[0][0] + res.foot0[0]
    hip1 = compass.hip(res.x)[0][0] + res.foot[0]
    assert float(res.value) == pytest.approx(float(hip1 - hip0), abs=1e-9)


def test_outcome_names_table():
    assert base.OUTCOME_NAMES[base.FALL] == "fall"
    assert simulate.outcome_name(base.DIVERGED) == "diverged"


def test_early_exit_gives_the_same_rollout(compass):
    kw = dict(seconds=20.0, options=simulate.SimOptions(stop_after=5, max_impacts=8))
    a = _run(compass, compass.default_state(), **kw)
    b = _run(compass, compass.default_state(), seconds=20.0,
             options=simulate.SimOptions(stop_after=5, max_impacts=8, early_exit=True))
    for name in ("x", "foot", "time", "value", "n_impacts", "outcome"):
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)))
    np.testing.assert_array_equal(np.asarray(a.impacts.x_post), np.asarray(b.impacts.x_post))
    xs = np.asarray(compass.default_state()) + np.array([[0, 0, 0, 0], [0, 0, 0.01, 0]])
    c = simulate.rollout_batch(compass, ZERO, None, xs, ground=terrain.slope(PHI), seconds=20.0,
                               options=simulate.SimOptions(stop_after=5, max_impacts=8,
                                                           early_exit=True))
    np.testing.assert_allclose(np.asarray(c.x[0]), np.asarray(a.x), rtol=0, atol=1e-12)


def test_simulated_seconds_are_counted_once_per_trajectory(compass):
    """profiling's meter of experience: a rollout adds its end time, a batch the sum over
    its lanes, and a rollout traced inside a compiled function nothing (its caller counts
it)."""
    from manifold_control import profiling

    counter, x0 = profiling.counter(), compass.default_state()
    before = counter.snapshot()
    one = _run(compass, x0, seconds=1.5)
    after_one = counter.snapshot()
    assert after_one.simulated_s - before.simulated_s == pytest.approx(float(one.time))
    batch = simulate.rollout_batch(compass, ZERO, None, jnp.stack([x0] * 3),
                                   ground=terrain.slope(PHI), seconds=0.7)
    after_batch = counter.snapshot()
    assert float(np.sum(batch.time)) == pytest.approx(3 * 0.7, abs=0.03)
    assert after_batch.simulated_s - after_one.simulated_s == pytest.approx(
        float(np.sum(batch.time)))
    jax.jit(lambda x: _run(compass, x, seconds=0.5).x)(x0)
    assert counter.snapshot().simulated_s == after_batch.simulated_s
    # lanes past ``lanes`` pad the batch to a shared program's shape: not counted
    simulate.rollout_batch(compass, ZERO, None, jnp.stack([x0] * 3), ground=terrain.slope(PHI),
                           seconds=0.7, lanes=2)
    assert counter.snapshot().simulated_s - after_batch.simulated_s == pytest.approx(
        float(np.sum(batch.time[:2])))


def _constant_torque(params, x):
    """A policy commanding ``params`` (1,) N m at the hip, whatever the state."""
    return params


def test_torques_saturate_at_the_walkers_limit():
    from manifold_control.walkers.compass_gait import CompassGait

    class Limited(CompassGait):
        torque_limit = 0.01

    walker, plain = Limited(), CompassGait()
    opts = simulate.SimOptions(dt=1e-2, record=True)
    ground = terrain.slope(-0.05)
    big = simulate.rollout(walker, _constant_torque, jnp.array([5.0]), walker.default_state(),
                           ground=ground, seconds=2.0, options=opts)
    at = simulate.rollout(plain, _constant_torque, jnp.array([0.01]), plain.default_state(),
                          ground=ground, seconds=2.0, options=opts)
    # 5 N m commanded on the limited walker is 0.01 N m applied: the same walk
    np.testing.assert_array_equal(np.asarray(big.dense.x), np.asarray(at.dense.x))
    np.testing.assert_array_equal(np.asarray(big.dense.u), 0.01)
    assert np.asarray(walker.saturate(jnp.array([-3.0, 0.004]))).tolist() == [-0.01, 0.004]
    assert plain.saturate(jnp.array([5.0])).tolist() == [5.0]
