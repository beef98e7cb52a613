"""Stochastic terrain models: seeding, exact JSON round trip, bins, stride grounds."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from manifold_control import stochastic_terrain as st
from manifold_control import terrain
from manifold_control.terrain import TerrainError


def test_iid_is_seeded_and_truncated():
    m = st.IidSlopes(-0.05, 0.02, lo=-0.08, hi=-0.03, seed=3)
    a = m.sample(np.random.default_rng(m.seed), 2000)
    b = m.sample(np.random.default_rng(m.seed), 2000)
    assert np.array_equal(a, b)
    assert a.min() >= -0.08 and a.max() <= -0.03
    assert not np.array_equal(a, m.sample(np.random.default_rng(4), 2000))
    c = st.IidSlopes(-0.05, 0.01).sample(np.random.default_rng(0), 20000)
    assert abs(c.mean() + 0.05) < 5e-4 and abs(c.std() - 0.01) < 5e-4


def test_iid_bins_cover_the_distribution():
    phi, p = st.IidSlopes(-0.05, 0.01).bins(20)
    assert phi.shape == p.shape == (20,)
    assert p.sum() == pytest.approx(1.0, abs=1e-12)
    assert np.dot(p, phi) == pytest.approx(-0.05, abs=1e-12)  # symmetric bins
    assert np.all(np.diff(phi) > 0)
    phi0, p0 = st.IidSlopes(-0.05, 0.0).bins(20)
    assert phi0.tolist() == [-0.05] and p0.tolist() == [1.0]


@pytest.mark.parametrize("model", [st.IidSlopes(-0.05, 0.01),
                                   st.IidSlopes(-0.05, 0.01, lo=-0.06, hi=-0.045)])
@pytest.mark.parametrize("n", [6, 10, 20])
def test_iid_bins_have_the_distributions_mean_and_variance(model, n):
    phi, p = model.bins(n)
    dist = model._dist()
    mean = np.dot(p, phi)
    assert mean == pytest.approx(dist.mean(), abs=1e-12)
    assert np.sqrt(np.dot(p, (phi - mean) ** 2)) == pytest.approx(dist.std(), rel=1e-12)
    lo, hi = model._bounds()
    assert np.all((phi >= lo) & (phi <= hi))


def test_walk_stays_in_range_steps_by_delta_and_is_stationary():
    m = st.InclineWalk(-0.15, 0.0, 0.01, seed=2)
    lengths, idx = m.realize(np.random.default_rng(0), 50000)
    assert np.all((lengths >= 0.4) & (lengths <= 1.2))
    assert np.all(np.abs(np.diff(idx)) == 1)
    assert idx.min() >= 0 and idx.max() == m.levels.size - 1
    freq = np.bincount(idx, minlength=m.levels.size) / idx.size
    assert np.max(np.abs(freq - m.stationary())) < 0.01
    pi = m.stationary()
    # stationarity: pi P = pi for the reflected walk
    moved = np.zeros_like(pi)
    for k in range(pi.size):
        for k2, p in m.move_probabilities(k):
            moved[k2] += pi[k] * p
    assert np.allclose(moved, pi)
    t = m.tiles(40)
    t.validate()
    assert len(t.tiles) == 40 and t == m.tiles(40) and t != m.tiles(40, seed=5)


def test_residual_bins_match_simulated_breaks():
    m = st.InclineWalk()
    at, p = m.residual_bins(6, 1.2)
    assert p.sum() == pytest.approx(1.0) and at[-1] == np.inf
    rng = np.random.default_rng(1)
    ends = np.cumsum(rng.uniform(0.4, 1.2, 200000))
    u = rng.uniform(10.0, ends[-1] - 10.0, 100000)
    d = ends[np.searchsorted(ends, u)] - u
    edges = np.linspace(0, 1.2, 7)
    freq = np.histogram(d, bins=np.append(edges, np.inf))[0] / d.size
    assert np.max(np.abs(freq - p)) < 0.01


@pytest.mark.parametrize("model", [st.IidSlopes(-0.04, 0.015, None, -0.01, 7),
                                   st.InclineWalk(-0.1, 0.02, 0.02, (0.3, 0.9), 11)])
def test_models_save_and_load_exactly(tmp_path, model):
    path = tmp_path / "m.json"
    st.save(path, model)
    data = json.loads(path.read_text())
    assert data["schema"] == st.SCHEMA and data["kind"] == model.kind
    back = st.load_any(path)
    assert back == model and type(back) is type(model)
    # a realization from the loaded model is the same
    rng_a, rng_b = np.random.default_rng(back.seed), np.random.default_rng(model.seed)
    if isinstance(model, st.IidSlopes):
        assert np.array_equal(back.sample(rng_a, 50), model.sample(rng_b, 50))
    else:
        assert np.array_equal(back.realize(rng_a, 50)[1], model.realize(rng_b, 50)[1])


def test_old_tile_terrain_files_still_load(tmp_path):
    path = tmp_path / "t.json"
    terrain.save(path, terrain.rough(1))
    assert st.load_any(path) == terrain.rough(1)
    assert terrain.load(path) == terrain.rough(1)


@pytest.mark.parametrize("data, words", [
    ({"schema": 1, "kind": "iid", "mean": -0.05, "std": -0.01}, "std"),
    ({"schema": 1, "kind": "cubic"}, "kind"),
    ({"schema": 2, "kind": "iid"}, "schema"),
    ({"schema": 1, "kind": "walk", "lo": 0.0, "hi": -0.1}, "below"),
    ({"schema": 1, "kind": "walk", "lo": -0.15, "hi": 0.0, "step": 0.04}, "whole"),
    ({"schema": 1, "kind": "iid", "mean": "a"}, "number"),
    ({"schema": 1, "kind": "iid", "bogus": 1}, "bogus"),
])
def test_bad_models_are_refused_in_one_line(tmp_path, data, words):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(TerrainError) as exc:
        st.load_any(path)
    assert words in str(exc.value) and "\n" not in str(exc.value)


def test_stride_ground_is_continuous_with_the_given_inclines():
    g = st.stride_ground(np.array([-0.05]), np.array([-0.02]), np.array([0.03]),
                         np.array([0.3]), np.array([0.8]))
    one = terrain.Terrain(jnp.asarray(g.xs[0]), jnp.asarray(g.ys[0]))
    assert float(terrain.height(one, jnp.asarray(0.0))) == 0.0
    for x, phi in ((-0.5, -0.05), (0.1, -0.05), (0.5, -0.02), (1.5, 0.03)):
        assert float(terrain.incline(one, jnp.asarray(x))) == pytest.approx(phi)
    for x in (0.3, 0.8):
        lo = float(terrain.height(one, jnp.asarray(x - 1e-9)))
        hi = float(terrain.height(one, jnp.asarray(x + 1e-9)))
        assert abs(hi - lo) < 1e-8
    assert g.xs.shape == (1, st.STRIDE_BREAKPOINTS)
