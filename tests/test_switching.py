"""Switching among controllers by the meshed chain: policy iteration on chains known in
closed form, the shared mesh on toy stride maps, and the blind switched stride function
against the chain by Monte Carlo."""

import numpy as np
import pytest
import scipy.sparse as sp

from manifold_control import stochastic_terrain as st
from manifold_control.analysis import markov, mfpt, switching
from manifold_control.walkers import base


def _toy(fail_above=np.inf, fail_below=-np.inf, fail_bin=None):
    """A 1-D stride map x' = 0.5 x + incline that fails where x' leaves
    [fail_below, fail_above], or on ``fail_bin``'s incline: as a mesh step (every point on
    every bin) and as a stride function of one ground per row (here a tuple of the
    rows' inclines (B, 1), where a walker's is a terrain)."""
    def land(x, phi):
        xn = 0.5 * x + phi
        ok = (xn[..., 0] <= fail_above) & (xn[..., 0] >= fail_below)
        if fail_bin is not None:
            ok &= ~np.isclose(phi[..., 0], fail_bin)
        return mfpt.StrideBatch(np.where(ok[..., None], xn, np.nan), ok,
                                np.where(ok, base.RUNNING, base.FALL), ok * 1.0, ok * 1.0)

    def mesh_step(x, before, after, at):
        return land(x[:, None, :], before[..., None])

    def strides(x, ground):
        return land(x, ground[0])
    return mesh_step, strides


def test_policy_iteration_picks_the_controller_whose_mfpt_is_largest():
    # two cells; controller 0 fails with 0.2 per stride, controller 1 with 0.05 from
    # cell 0 and 0.5 from cell 1: the best policy is 1 in cell 0 and 0 in cell 1
    q0 = sp.csr_matrix([[0.4, 0.4], [0.4, 0.4]])
    q1 = sp.csr_matrix([[0.95, 0.0], [0.25, 0.25]])
    best = switching.best_switching([q0, q1])
    assert list(best.choice) == [1, 0]
    exact = markov.first_passage(sp.csr_matrix([[0.95, 0.0], [0.4, 0.4]]))
    assert np.allclose(best.cell_mfpt, exact)
    assert np.all(best.cell_mfpt >= best.own_mfpt.max(axis=0) - 1e-9)
    # brute force over the four policies
    for c0 in (0, 1):
        for c1 in (0, 1):
            rows = sp.vstack([[q0, q1][c0][0], [q0, q1][c1][1]])
            assert np.all(markov.first_passage(rows) <= best.cell_mfpt + 1e-9)


def test_a_controller_that_never_fails_is_chosen():
    q0 = sp.csr_matrix([[0.9, 0.0], [0.0, 0.9]])
    q1 = sp.csr_matrix([[1.0, 0.0], [0.0, 0.5]])
    best = switching.best_switching([q0, q1])
    assert list(best.choice) == [1, 0] and np.isinf(best.cell_mfpt[0])
    assert best.cell_mfpt[1] == pytest.approx(10.0)


def test_shared_mesh_of_state_independent_controllers_picks_the_safer_one():
    model = st.IidSlopes(0.0, 1.0)
    bins = mfpt.terrain_bins(model, 9)
    edge, middle = bins.before[0, 0], bins.before[0, 4]
    steps = [_toy(fail_bin=middle)[0], _toy(fail_bin=edge)[0]]
    msh = switching.grow(steps, np.zeros((2, 1)), bins, spacing=0.2)
    assert not msh.capped and len(msh.qs) == 2
    best = switching.best_switching(msh.qs)
    assert np.all(best.choice == 1)
    assert np.allclose(best.cell_mfpt, 1 / bins.prob[0, 0])
    assert np.allclose(best.own_mfpt[0], 1 / bins.prob[0, 4])


def test_switching_beats_each_controller_and_monte_carlo_agrees():
    # controller 0 fails above 0.25, controller 1 below -0.25: from a high state take 1
    model = st.IidSlopes(0.0, 0.12, seed=3)
    pair = [_toy(fail_above=0.25), _toy(fail_below=-0.25)]
    msh = switching.grow([p[0] for p in pair], np.zeros((1, 1)), mfpt.terrain_bins(model, 40),
                         spacing=0.002)
    best = switching.best_switching(msh.qs)
    x = msh.states[:, 0]
    assert np.all(best.choice[x > 0.1] == 1) and np.all(best.choice[x < -0.1] == 0)
    assert np.all(best.cell_mfpt >= best.own_mfpt.max(axis=0) - 1e-6)
    start = int(np.argmin(np.abs(x)))
    assert best.cell_mfpt[start] > 1.5 * best.own_mfpt[:, start].max()

    switched = switching.Switched(tuple(p[1] for p in pair), msh.states, best.choice,
                                  msh.scale)

    def step(xs, feet, rng):
        return switched(xs, (model.sample(rng, xs.shape[0])[:, None],))

    mc = mfpt.walks_until_failure(step, np.zeros(1), walks=3000, batch=500, step_cap=10**5,
                                  seed=4)
    assert mc.ci_low <= best.cell_mfpt[start] <= mc.ci_high


def test_switched_rows_get_their_chosen_controllers_strides():
    _, s0 = _toy(fail_above=0.0)
    _, s1 = _toy(fail_below=10.0)  # always fails
    cells = np.array([[-1.0], [1.0]])
    switched = switching.Switched((s0, s1), cells, np.array([0, 1]), np.ones(1))
    x = np.array([[-0.8], [0.9], [-0.3], [2.0]])
    ground = (np.array([[0.1], [0.1], [0.3], [0.1]]),)
    res = switched(x, ground)
    assert list(switched.pick(x)) == [0, 1, 0, 1]
    assert list(res.ok) == [True, False, False, False]
    assert res.x[0, 0] == pytest.approx(-0.3) and np.isnan(res.x[1, 0])


def test_the_sighted_lookup_takes_the_cells_of_the_level_under_the_stance_foot():
    # one state, two levels: level 0 (incline -0.1) chooses controller 0, level 1
    # (incline 0.0) controller 1; blind, the nearest cell of either level decides
    cells = np.array([[0.0], [0.0], [1.0]])
    level, choice = np.array([0, 1, 1]), np.array([0, 1, 1])
    sighted = switching.Switched((None, None), cells, choice, np.ones(1),
                                 np.array([-0.1, 0.0]), level)
    x = np.array([[0.1], [0.1], [0.9]])
    assert list(sighted.pick(x, np.array([-0.1, 0.0, -0.1]))) == [0, 1, 0]
    blind = switching.Switched((None, None), cells, choice, np.ones(1))
    assert blind.pick(x)[2] == 1

    def incline_of(k):  # a stride function that returns its own index and the incline
        def strides(xs, ground):
            phi = np.arctan(-ground[1][:, :1])
            n = xs.shape[0]
            return mfpt.StrideBatch(np.hstack([phi, np.full((n, 1), k)]), np.ones(n, bool),
                                    np.full(n, base.RUNNING), np.ones(n), np.ones(n))
        return strides

    sighted = switching.Switched((incline_of(0), incline_of(1)), cells, choice, np.ones(1),
                                 np.array([-0.1, 0.0]), level)
    res = sighted(x, st.slope_ground(np.array([-0.1, 0.0, -0.1])))
    assert np.allclose(res.x[:, 0], [-0.1, 0.0, -0.1]) and list(res.x[:, 1]) == [0, 1, 0]
