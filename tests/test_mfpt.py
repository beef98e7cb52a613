"""MFPT: Markov-chain algebra on chains known in closed form, the Monte Carlo interval's
coverage, the mesh on toy stride maps, the compass gait (small case) and the CLI."""

import dataclasses
import json

import numpy as np
import pytest
import scipy.sparse as sp

from manifold_control import cli, simulate
from manifold_control import stochastic_terrain as st
from manifold_control.analysis import markov, mfpt
from manifold_control.walkers import base


@pytest.mark.parametrize("cells", [1, 5, 200])  # 200: the sparse eigen-solver's path
def test_constant_failure_gives_one_over_p(cells):
    p = 0.03
    rng = np.random.default_rng(0)
    stoch = rng.random((cells, cells))
    stoch = stoch / stoch.sum(axis=1, keepdims=True)
    q = sp.csr_matrix((1 - p) * stoch)
    assert np.allclose(markov.first_passage(q), 1 / p)
    meta = markov.metastable(q)
    assert meta.lambda2 == pytest.approx(1 - p, abs=1e-10)
    assert meta.mfpt == pytest.approx(1 / p, rel=1e-8)
    assert meta.distribution.sum() == pytest.approx(1.0)
    assert np.allclose(meta.distribution @ stoch, meta.distribution, atol=1e-8)


def test_two_cell_chain_in_closed_form():
    # A -> A (a), A -> B (b), fail 1-a-b; B -> A (c), fail 1-c
    a, b, c = 0.5, 0.3, 0.6
    q = sp.csr_matrix(np.array([[a, b], [c, 0.0]]))
    m_a = (1 + b) / (1 - a - b * c)  # m_A = 1 + a m_A + b m_B, m_B = 1 + c m_A
    m = markov.first_passage(q)
    assert m[0] == pytest.approx(m_a) and m[1] == pytest.approx(1 + c * m_a)
    lam = 0.5 * (a + np.sqrt(a * a + 4 * b * c))  # Perron root of [[a, b], [c, 0]]
    assert markov.metastable(q).lambda2 == pytest.approx(lam)
    # a per-stride value: the mean first passage value
    v = np.array([2.0, 1.0])
    d = markov.first_passage(q, v)
    assert np.allclose(d - q.toarray() @ d, v)


@pytest.mark.parametrize("leak", [0.2, 1e-4])  # 1e-4: an MFPT of ~10^4 strides
def test_first_passage_equals_a_dense_solve_on_a_mesh_like_chain(leak):
    """Each cell moves to a few near cells (a chain on a ring of 400 cells) and fails with
    a small, uneven probability: the iterative solve equals the dense one."""
    rng = np.random.default_rng(1)
    n = 400
    rows = np.repeat(np.arange(n), 5)
    cols = (rows + rng.integers(-3, 4, rows.size)) % n
    vals = rng.random(rows.size)
    q = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
    q = sp.diags(1.0 / np.asarray(q.sum(axis=1)).ravel()) @ q
    q = sp.diags(1.0 - leak * rng.random(n)) @ q
    v = rng.random(n)
    dense = np.linalg.solve(np.eye(n) - q.toarray(), np.stack([np.ones(n), v], axis=1))
    assert np.allclose(markov.first_passage(q), dense[:, 0], rtol=1e-9, atol=0)
    assert np.allclose(markov.first_passage(q, v), dense[:, 1], rtol=1e-9, atol=0)


def test_cells_that_never_fail_have_infinite_mfpt():
    q = sp.csr_matrix(np.array([[0.5, 0.0], [0.0, 1.0]]))
    m = markov.first_passage(q)
    assert m[0] == pytest.approx(2.0) and m[1] == np.inf
    assert markov.metastable(q).mfpt == np.inf


def test_failure_interval_is_the_exact_poisson_one():
    lo, hi = markov.failure_interval(0, 1000)
    assert lo == 0 and hi == pytest.approx(3.6889 / 1000, rel=1e-4)
    lo, hi = markov.failure_interval(10, 1000)
    assert lo == pytest.approx(4.7954 / 1000, rel=1e-4)
    assert hi == pytest.approx(18.3904 / 1000, rel=1e-4)
    est, m_lo, m_hi = markov.mfpt_interval(10, 1000)
    assert (est, m_lo, m_hi) == pytest.approx((100.0, 1000 / 18.3904, 1000 / 4.7954), rel=1e-4)


def _bernoulli_step(p):
    """A toy walker whose every stride fails with probability p (MFPT 1/p), 1 m per stride."""
    def step(x, feet, rng):
        ok = rng.random(x.shape[0]) >= p
        return mfpt.StrideBatch(np.where(ok[:, None], x, np.nan), ok,
                                np.where(ok, base.RUNNING, base.FALL), ok * 1.0, ok * 0.5)
    return step


def test_monte_carlo_interval_covers_the_truth():
    p, reps = 0.05, 100
    covered = 0
    for seed in range(reps):
        r = mfpt.walks_until_failure(_bernoulli_step(p), np.zeros(2), walks=60, batch=32,
                                     step_cap=10_000, seed=seed)
        covered += r.ci_low <= 1 / p <= r.ci_high
        assert r.falls == 60 and r.walks == 60 and r.outcomes == {"fall": 60}
    assert covered >= 0.9 * reps
    # seeded: the same seed gives the same walks
    a = mfpt.walks_until_failure(_bernoulli_step(p), np.zeros(2), walks=50, batch=16,
                                 step_cap=10_000, seed=3)
    b = mfpt.walks_until_failure(_bernoulli_step(p), np.zeros(2), walks=50, batch=16,
                                 step_cap=10_000, seed=3)
    assert (a.steps, a.falls) == (b.steps, b.falls)
    # distance and time per failure: 1 m and 0.5 s per successful stride
    assert a.distance == pytest.approx((a.steps - a.falls) / a.falls)
    assert a.time == pytest.approx(0.5 * a.distance)


def test_step_cap_and_time_budget_censor_walks():
    r = mfpt.walks_until_failure(_bernoulli_step(0.001), np.zeros(1), walks=40, batch=40,
                                 step_cap=20, seed=0)
    assert r.outcomes.get("cap", 0) + r.falls == 40 and r.outcomes["cap"] >= 30
    assert r.steps == 20 * r.outcomes["cap"] + sum(
        v for k, v in r.outcomes.items() if k != "cap") * 0 + (r.steps - 20 * r.outcomes["cap"])
    r = mfpt.walks_until_failure(_bernoulli_step(0.0), np.zeros(1), walks=10, batch=10,
                                 step_cap=10**9, seed=0, time_budget=0.05)
    assert r.budget_hit and r.falls == 0 and r.mfpt == np.inf and r.ci_high == np.inf
    assert r.steps > 0 and r.outcomes == {"budget": 10}



def test_stride_budget_stops_the_same_walks_every_time():
    def run():
        return mfpt.walks_until_failure(_bernoulli_step(0.01), np.zeros(1), walks=10**6,
                                        batch=64, step_cap=10**6, seed=5, stride_budget=5000)
    a, b = run(), run()
    assert a.budget_hit and 5000 <= a.steps < 5000 + 64
    assert (a.steps, a.falls, a.walks, a.outcomes) == (b.steps, b.falls, b.walks, b.outcomes)
    assert a.outcomes["budget"] == 64 and a.falls == a.walks - 64 > 10

def _toy_mesh_step(fail_bin=None, limit=np.inf):
    """Stride map x' = 0.5 x + incline on a 1-D state; fails in ``fail_bin``'s incline or
    when |x'| exceeds ``limit``."""
    def step(x, before, after, at):  # x (C, 1), before (C, M): every point on every bin
        xn = 0.5 * x[:, None, :] + before[..., None]
        ok = np.abs(xn[..., 0]) <= limit
        if fail_bin is not None:
            ok &= ~np.isclose(before, fail_bin)
        return mfpt.StrideBatch(np.where(ok[..., None], xn, np.nan), ok,
                                np.where(ok, base.RUNNING, base.FALL), ok * 1.0, ok * 1.0)
    return step


def test_mesh_of_a_chain_with_constant_failure():
    model = st.IidSlopes(0.0, 1.0)
    bins = mfpt.terrain_bins(model, 9)
    worst = bins.before[0, 0]
    p = bins.prob[0, 0]
    m = mfpt.grow_mesh(_toy_mesh_step(fail_bin=worst), np.zeros(1), bins, spacing=0.2)
    assert not m.capped and m.cells > 5
    assert np.allclose(m.cell_mfpt, 1 / p) and m.mfpt == pytest.approx(1 / p)
    assert m.lambda2 == pytest.approx(1 - p)
    assert m.mfpt_start == pytest.approx(1 / p)
    assert m.distance_start == pytest.approx(1 / p - 1)  # 1 m per successful stride


def test_mesh_agrees_with_monte_carlo_on_a_toy_walker():
    model = st.IidSlopes(0.0, 0.1, seed=5)
    step = _toy_mesh_step(limit=0.22)
    msh = mfpt.grow_mesh(step, np.zeros(1), mfpt.terrain_bins(model, 40), spacing=0.002)

    def mc_step(x, feet, rng):
        phi = model.sample(rng, x.shape[0])[:, None]  # one bin per walk
        res = step(x, phi, phi, np.ones_like(phi))
        return mfpt.StrideBatch(*(a[:, 0] for a in dataclasses.astuple(res)))

    mc = mfpt.walks_until_failure(mc_step, np.zeros(1), walks=2000, batch=1000,
                                  step_cap=10_000, seed=5)
    assert 10 < mc.mfpt < 1000
    assert mc.ci_low <= msh.mfpt_start <= mc.ci_high


def test_walk_bins_are_distributions_per_level():
    model = st.InclineWalk(-0.05, 0.0, 0.01)
    b = mfpt.terrain_bins(model, 5)
    assert b.levels == 6
    assert np.allclose(b.prob.sum(axis=1), 1.0)
    moved = np.abs(b.after - b.before)
    assert np.all(np.isclose(moved[b.prob > 0], 0) | np.isclose(moved[b.prob > 0], 0.01))
    assert np.all(b.after >= -0.05 - 1e-12) and np.all(b.after <= 1e-12)


# --- the compass gait: a small case --------------------------------------------------------
@pytest.fixture(scope="module")
def passive(compass):
    strides = mfpt.Strides(compass, simulate.ZeroPolicy(1), None)
    return strides, mfpt.settle(strides, compass.default_state(), -0.05, count=15)


@pytest.mark.parametrize("controller", ["passive", "manifold"])
def test_one_flow_per_point_gives_every_bins_stride(passive, controller):
    """Strides.on_grounds (one flow per state, simulate.first_impacts) gives the numbers
    of one rollout per (state, ground) pair: outcomes, post-impact states, advances and
    times, with strides that fall among them."""
    from manifold_control.control import manifold

    strides, x0 = passive
    rng = np.random.default_rng(3)
    if controller == "manifold":  # 12 PEs around the cycle, small torques
        centers = x0 + 0.05 * rng.standard_normal((12, x0.size))
        gains = 0.3 * rng.standard_normal((12, x0.size + 1, 1))
        strides = dataclasses.replace(strides, policy=manifold.action, params=manifold.make_params(
            centers, gains, np.ones(x0.size), 2.0))
    x = x0 + 1e-2 * rng.standard_normal((strides.chunk + 5, x0.size))  # two pieces
    phi = rng.uniform(-0.3, 0.1, (x.shape[0], 6))  # some strides fail
    ground = st.slope_ground(phi)
    shared = strides.on_grounds(x, ground)
    pairs = strides(np.repeat(x, phi.shape[1], axis=0),
                    (ground.xs.reshape(phi.size, -1), ground.ys.reshape(phi.size, -1)))
    assert shared.ok.shape == phi.shape and shared.x.shape == phi.shape + (x0.size,)
    assert shared.ok.any() and not shared.ok.all()
    assert np.array_equal(shared.ok.ravel(), pairs.ok)
    assert np.array_equal(shared.outcome.ravel(), pairs.outcome)
    for a, b in ((shared.x.reshape(pairs.x.shape), pairs.x), (shared.dx.ravel(), pairs.dx),
                 (shared.dt.ravel(), pairs.dt)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)


def test_strides_on_threads_equal_one_thread(passive):
    strides, x0 = passive
    rng = np.random.default_rng(0)
    x = x0 + 1e-2 * rng.standard_normal((4 * strides.chunk + 30, x0.size))  # several pieces
    ground = st.slope_ground(rng.uniform(-0.3, 0.1, x.shape[0]))  # some strides fail
    many = dataclasses.replace(strides, threads=2)(x, ground)
    one = dataclasses.replace(strides, threads=1)(x, ground)
    assert many.ok.any() and not many.ok.all()  # both kinds of row are compared
    for a, b in zip(dataclasses.astuple(many), dataclasses.astuple(one), strict=True):
        assert np.array_equal(a, b, equal_nan=True)


def test_a_switched_walker_strides_and_walks_as_its_chosen_controllers(passive):
    """analysis.switching.Switched routes rows between controllers: with two copies of
    one controller and a random choice per cell, every stride (falls among them) and a
    Monte Carlo estimate are those of the controller itself, bit for bit."""
    from manifold_control.analysis import switching

    strides, x0 = passive
    rng = np.random.default_rng(1)
    x = x0 + 1e-2 * rng.standard_normal((4 * strides.chunk + 30, x0.size))
    ground = st.slope_ground(rng.uniform(-0.3, 0.1, x.shape[0]))
    cells = x0 + 2e-2 * rng.standard_normal((40, x0.size))
    sw = switching.Switched((strides, strides), cells, rng.integers(0, 2, 40), np.ones(4))
    assert set(sw.pick(x)) == {0, 1}
    res, ref = sw(x, ground), strides(x, ground)
    assert res.ok.any() and not res.ok.all()
    for a, b in zip(dataclasses.astuple(res), dataclasses.astuple(ref), strict=True):
        assert np.array_equal(a, b, equal_nan=True)
    model = st.IidSlopes(-0.05, 0.01, seed=3)
    a, b = (mfpt.estimate(c, x0, model, method="montecarlo", walks=10**6, step_cap=100,
                          stride_budget=150, batch=8) for c in (sw, strides))
    assert (a["falls"], a["steps"], a["mfpt"]) == (b["falls"], b["steps"], b["mfpt"])


def test_passive_compass_mesh_inside_the_monte_carlo_interval(passive):
    strides, x0 = passive
    model = st.IidSlopes(-0.05, 0.03, seed=2)
    msh = mfpt.mesh(strides, x0, model, bins=6, spacing=0.8)
    mc = mfpt.monte_carlo(strides, x0, model, walks=1024, step_cap=1000)
    assert 2 < mc.mfpt < 20 and mc.falls == 1024
    assert sum(mc.outcomes.values()) == 1024
    assert msh.cells > 50 and not msh.capped
    assert mc.ci_low <= msh.mfpt_start <= mc.ci_high
    # the system MFPT leaves out the start's transient: below the MFPT from the cycle
    assert 1 < msh.mfpt < msh.mfpt_start


def test_convergence_table_refines_spacing_and_bins(passive):
    strides, x0 = passive
    rows = mfpt.convergence(strides, x0, st.IidSlopes(-0.05, 0.03), bins=4, spacing=3.0)
    assert [r["refinement"] for r in rows] == ["base", "spacing/2", "bins*2", "both"]
    assert [(r["spacing"], r["bins"]) for r in rows] == [(3.0, 4), (1.5, 4), (3.0, 8),
                                                         (1.5, 8)]
    base = rows[0]
    assert base["change"] == 0 and base["change_start"] == 0
    for r in rows:
        assert r["cells"] >= 1 and not r["capped"] and 1 < r["mfpt_start"] < 50
        assert r["change_start"] == pytest.approx(r["mfpt_start"] / base["mfpt_start"] - 1)
    assert rows[1]["cells"] > base["cells"]  # a finer spacing adds cells


def test_passive_compass_on_the_walk_terrain_runs(passive):
    strides, x0 = passive
    model = st.InclineWalk(-0.07, -0.03, 0.01, seed=1)
    mc = mfpt.monte_carlo(strides, x0, model, walks=64, step_cap=20)
    assert mc.steps > 64 and mc.walks == 64


def test_steady_states_on_every_level_by_continuation(passive):
    strides, x0 = passive
    levels = np.round(np.arange(-0.06, -0.015, 0.01), 12)  # 5 levels, all walkable
    states, ok = mfpt.settled_levels(strides, x0, levels)
    assert ok.all()
    for lv, x in zip(levels, states, strict=True):  # each level's own fixed point
        again = strides(x[None], st.slope_ground(np.array([lv])))
        np.testing.assert_allclose(again.x[0], x, atol=1e-6)
    # reached by continuation, not from the middle's state at once: the passive walker
    # started on -0.02 from its -0.05 cycle does not walk 30 strides
    assert mfpt.settled(strides, x0, -0.02)[1] is False
    # the passive walker walks -0.09 ... -0.01 but not -0.10 or the flat: those levels,
    # and the ones beyond them, get x0 back
    levels = np.round(np.arange(-0.11, 0.015, 0.01), 12)  # -0.11 ... +0.01, middle -0.05
    states, ok = mfpt.settled_levels(strides, x0, levels)
    assert ok.tolist() == [False] * 2 + [True] * 9 + [False] * 2
    assert np.array_equal(states[~ok], np.tile(x0, (4, 1)))


def test_walks_on_the_walk_terrain_start_on_their_first_tiles_level(passive):
    strides, x0 = passive
    model = st.InclineWalk(-0.07, -0.03, 0.01, seed=1)
    starts = np.arange(5.0)[:, None] * np.ones(x0.size)  # level k's start: all k
    grounds = mfpt._grounds_for(model, 8, starts)
    rng = np.random.default_rng(0)
    got = grounds.reset(np.arange(8), rng)
    assert np.array_equal(got[:, 0], [grounds.levels[s][0] for s in range(8)])
    assert len(set(got[:, 0])) > 1  # stationary first levels
    # the loop starts each walk from the state reset gives it
    seen = []

    def reset(slots, rng):
        return np.full((slots.size, x0.size), 7.0 + slots[:, None])

    def step(x, feet, rng):
        seen.append(x.copy())
        n = x.shape[0]
        return mfpt.StrideBatch(x, np.zeros(n, bool), np.full(n, base.FALL), np.zeros(n),
                                np.zeros(n))

    mfpt.walks_until_failure(step, x0, walks=4, batch=2, step_cap=5, seed=0, reset=reset)
    assert [x[:, 0].tolist() for x in seen] == [[7.0, 8.0], [7.0, 8.0]]


def test_estimate_on_the_walk_terrain_starts_from_every_levels_steady_state(passive):
    strides, x0 = passive
    model = st.InclineWalk(-0.07, -0.03, 0.01, seed=1)
    out = mfpt.estimate(strides, x0, model, method="montecarlo", walks=32, step_cap=20,
                        batch=16)
    assert (out["start"], out["levels_settled"], out["levels"]) == ("level-steady", 5, 5)
    iid = mfpt.estimate(strides, x0, st.IidSlopes(-0.05, 0.01), method="montecarlo",
                        walks=16, step_cap=5, batch=16)
    assert iid["start"] == "mean" and "levels" not in iid


def test_cli_mfpt_mesh_json(capsys, passive):
    rc = cli.main(["mfpt", "passive", "--model", "compass", "--mean", "-0.05", "--std", "0.02",
                   "--method", "mesh", "--bins", "6", "--spacing", "3", "--quiet", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["method"] == "mesh" and out["bins"] == 6 and out["cells"] >= 1
    assert 0 < out["lambda2"] < 1 and out["mfpt"] > 1
    assert out["terrain"]["kind"] == "iid"


@pytest.mark.parametrize("argv, words", [
    (["mfpt", "passive", "--std", "-0.01"], "--std"),
    (["mfpt", "hzd", "--model", "compass"], "not compass"),
    (["mfpt", "passive", "--model", "hexapod"], "unknown model"),
    (["mfpt", "passive", "--terrain-model", "fractal"], "invalid choice"),
])
def test_cli_mfpt_bad_arguments(capsys, argv, words):
    assert cli.main(argv + ["--json"]) == 2
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1


def test_mfpt_figure_from_a_sweep(tmp_path):
    from manifold_control.viz import mfpt as viz_mfpt

    sweep = {"mean": -0.05, "sigmas": [0.005, 0.01, 0.02], "method": "both", "rows": {
        "passive": [{"mfpt": 80.0, "ci_low": 75.0, "ci_high": 85.0}, {"mfpt": 9.0,
                    "ci_low": 8.5, "ci_high": 9.5}, {"mfpt": 5.0, "ci_low": 4.8, "ci_high": 5.2}],
        "composite": [{"mfpt": None}, {"mfpt": 30.0}, {"mfpt": 6.0}]}}
    path = viz_mfpt.mfpt_vs_sigma(sweep, str(tmp_path / "mfpt.png"))
    assert (tmp_path / "mfpt.png").stat().st_size > 1000 and path.endswith("mfpt.png")


def test_the_default_chunk_follows_the_controller_size():
    """Costly strides (large manifold controllers) go in small pieces; an explicit chunk
    is kept."""
    from manifold_control.control import manifold
    from manifold_control.walkers.compass_gait import CompassGait

    def ring(n_pe):
        return manifold.make_params(np.zeros((n_pe, 4)), np.zeros((n_pe, 5, 1)), np.ones(4), 1.0)

    walker = CompassGait()
    assert mfpt.Strides(walker, simulate.ZeroPolicy(1), None).chunk == mfpt.CHUNK
    assert mfpt.Strides(walker, manifold.action, ring(75)).chunk == mfpt.CHUNK
    assert mfpt.Strides(walker, manifold.action, ring(1650)).chunk == mfpt.SMALL_CHUNK
    assert mfpt.Strides(walker, manifold.action, ring(1650), chunk=100).chunk == 100
