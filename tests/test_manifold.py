"""Tests of the manifold-control policy (Erez & Smart 2007, eqs. 1-3) and its fast evaluation."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from manifold_control import simulate
from manifold_control.control import manifold as mf

N_STATE = 4
SCALE = np.array([1.0, 2.0, 0.5, 0.25])


def closed_cycle(n: int, k: int = 1500) -> np.ndarray:
    """A smooth closed curve in R^n (a stand-in for a gait's limit cycle); (k, n)."""
    th = np.linspace(0.0, 2.0 * np.pi, k, endpoint=False)
    cols = [
        np.cos((1 + j // 2 % 2) * th + (0.0 if j % 2 == 0 else np.pi / 2)) / (1 + j // 2)
        + 0.1 * np.sin(3 * th + j)
        for j in range(n)
    ]
    return np.stack(cols, axis=1) / SCALE[:n] if n == N_STATE else np.stack(cols, axis=1)


def ring_params(m: int = 1, n_pe: int = 75, seed: int = 0) -> tuple[mf.ManifoldParams, np.ndarray]:
    """A ring of PEs along closed_cycle with the 40 % sigma and random gains."""
    cycle = closed_cycle(N_STATE)
    centers = mf.place_centers(cycle, n_pe, SCALE)
    sigma, _ = mf.choose_sigma(centers, SCALE, cycle)
    gains = np.random.default_rng(seed).normal(size=(n_pe, N_STATE + 1, m))
    return mf.make_params(centers, gains, SCALE, sigma), cycle


def stacked(n_rings: int, m: int = 1, seed: int = 1) -> tuple[mf.ManifoldParams, np.ndarray]:
    """n_rings noisy copies of the ring, stacked two PE spacings apart (a composite)."""
    base, _ = ring_params(m)
    rng = np.random.default_rng(seed)
    c0 = np.asarray(base.centers)
    spacing = np.median(np.linalg.norm(np.diff(c0 * SCALE, axis=0), axis=1))
    direction = rng.normal(size=N_STATE)
    direction /= np.linalg.norm(direction)
    centers = np.concatenate(
        [
            c0 * (1 + 0.01 * r)
            + (2.0 * r * direction + 0.1 * rng.normal(size=c0.shape)) * spacing / SCALE
            for r in range(n_rings)
        ]
    )
    gains = rng.normal(size=(len(centers), N_STATE + 1, m))
    ring_id = np.repeat(np.arange(n_rings), len(c0))
    return mf.make_params(centers, gains, SCALE, base.sigma), ring_id


def near_states(params: mf.ManifoldParams, k: int, seed: int = 2) -> np.ndarray:
    """States within about one PE spacing of random PEs; (k, n)."""
    rng = np.random.default_rng(seed)
    c = np.asarray(params.centers)
    width = 0.5 / math.sqrt(float(params.sigma))
    return c[rng.integers(0, len(c), k)] + width * rng.normal(size=(k, N_STATE)) / SCALE


def far_states(params: mf.ManifoldParams, k: int, seed: int = 3) -> np.ndarray:
    """States 1e3 scaled units away from the PEs; (k, n)."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(k, N_STATE))
    v *= 1e3 / np.linalg.norm(v, axis=1, keepdims=True)
    return np.asarray(params.centers)[rng.integers(0, len(params.centers), k)] + v / SCALE


_act = jax.jit(mf.action)
_jac = jax.jit(mf.action_state_jacobian)
_jac_rev = jax.jit(jax.jacrev(mf.action, argnums=1))
_dense = jax.jit(jax.vmap(mf.action, (None, 0)))
_fast = jax.jit(jax.vmap(mf.action_fast, (None, 0)))
_prepared = jax.jit(jax.vmap(mf.action_prepared, (None, 0)))
_fast_and_level = jax.jit(
    jax.vmap(lambda index, x: (mf.action_fast(index, x), mf.fast_level(index, x)), (None, 0))
)


def reference_action(params: mf.ManifoldParams, x: np.ndarray) -> np.ndarray:
    """Eqs. 1-3 written out in NumPy (no shift: only for states near the PEs)."""
    c, g = np.asarray(params.centers), np.asarray(params.gains)
    d = (x - c) * np.asarray(params.scale)
    w = np.exp(-float(params.sigma) * np.sum(d * d, axis=1) + np.asarray(params.log_prior))
    mu = np.stack([np.concatenate([[1.0], di]) @ gi for di, gi in zip(d, g, strict=True)])
    return w @ mu / w.sum()


def rel_err(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


# --- eqs. 1-3 ---------------------------------------------------------------------------


def test_make_params_float64_and_shape_checks():
    p = mf.make_params(np.zeros((3, 2)), np.zeros((3, 3, 1)), [1, 1], 2)
    assert all(leaf.dtype == jnp.float64 for leaf in p)
    assert np.all(np.asarray(p.log_prior) == 0.0)
    with pytest.raises(ValueError, match="gains"):
        mf.make_params(np.zeros((3, 2)), np.zeros((3, 2, 1)), [1, 1], 2)
    with pytest.raises(ValueError, match="scale"):
        mf.make_params(np.zeros((3, 2)), np.zeros((3, 3, 1)), [1, 1, 1], 2)
    with pytest.raises(ValueError, match="log_prior"):
        mf.make_params(np.zeros((3, 2)), np.zeros((3, 3, 1)), [1, 1], 2, np.zeros(2))


def test_action_matches_written_out_equations():
    p, _ = ring_params(m=2)
    for x in near_states(p, 5):
        np.testing.assert_allclose(mf.action(p, x), reference_action(p, x), rtol=1e-12)
        mu = mf.local_actions(p, x)
        a = mf.activation(p, x)
        np.testing.assert_allclose(a.sum(), 1.0, rtol=1e-14)
        np.testing.assert_allclose(mf.action(p, x), a @ mu, rtol=1e-12)


def test_features_reproduce_action_and_activation():
    p, _ = ring_params(m=3)
    x = near_states(p, 1)[0]
    f = mf.features(p, x)
    assert f.shape == (75, N_STATE + 1)
    np.testing.assert_allclose(jnp.einsum("ik,ikj->j", f, p.gains), mf.action(p, x), rtol=1e-13)
    np.testing.assert_allclose(f[:, 0], mf.activation(p, x), rtol=1e-13)


def test_zero_policy_is_exactly_zero():
    p, _ = ring_params(m=2)
    p = p._replace(gains=jnp.zeros_like(p.gains))
    states = np.concatenate([near_states(p, 20), far_states(p, 20)])
    assert np.all(np.asarray(_dense(p, states)) == 0.0)
    assert np.all(np.asarray(_fast(mf.build_fast_index(p), states)) == 0.0)
    assert np.all(np.asarray(_prepared(mf.prepare(p), states)) == 0.0)


def test_far_states_are_finite_and_follow_the_nearest_pe():
    p, _ = ring_params(m=2)
    for x in far_states(p, 10):
        u = mf.action(p, x)
        assert np.all(np.isfinite(u))
        log_w = np.asarray(mf.log_weights(p, x))
        assert float(mf.log_max_weight(p, x)) == log_w.max() < -1e4
        assert bool(mf.is_far(p, x))
        # far away the gap between the best two log-weights is huge: the nearest PE rules
        if np.sort(log_w)[-1] - np.sort(log_w)[-2] > 50:
            nearest = int(np.argmax(log_w))
            np.testing.assert_allclose(u, mf.local_actions(p, x)[nearest], rtol=1e-12)
    assert not bool(mf.is_far(p, np.asarray(p.centers[0])))


def test_log_prior_masks_pes():
    p, _ = ring_params(m=2)
    keep = np.arange(75) < 30
    masked = p._replace(log_prior=jnp.where(keep, 0.0, mf.MASKED_LOG_PRIOR))
    sub = mf.make_params(p.centers[:30], p.gains[:30], p.scale, p.sigma)
    states = np.concatenate([near_states(p, 5), far_states(p, 3)])
    np.testing.assert_allclose(_dense(masked, states), _dense(sub, states), rtol=1e-13)


def test_linear_controller_is_reproduced_to_round_off():
    p, _ = ring_params(m=2)
    rng = np.random.default_rng(4)
    k_gain, k0 = rng.normal(size=(2, N_STATE)), rng.normal(size=2)
    train = near_states(p, 3000, seed=5)
    gains, report = mf.fit_gains(p.centers, SCALE, float(p.sigma), train, train @ k_gain.T + k0)
    assert gains.shape == (75, N_STATE + 1, 2)
    assert report["rel_rms"] < 1e-12 and report["max_abs"] < 1e-10
    assert report["rank"] == 75 * (N_STATE + 1)
    fitted = mf.make_params(p.centers, gains, SCALE, p.sigma)
    test = near_states(p, 200, seed=6)
    u = _dense(fitted, test)
    assert rel_err(u, test @ k_gain.T + k0) < 1e-10
    # and the exact representation G_i = [K c_i + k0; M^-1 K^T] holds everywhere
    exact = np.concatenate(
        [
            (np.asarray(p.centers) @ k_gain.T + k0)[:, None, :],
            np.broadcast_to((k_gain / SCALE).T, (75, N_STATE, 2)),
        ],
        axis=1,
    )
    ep = mf.make_params(p.centers, exact, SCALE, p.sigma)
    states = np.concatenate([test, far_states(p, 20)])
    assert rel_err(_dense(ep, states), states @ k_gain.T + k0) < 1e-10


def test_fit_gains_ridge_and_zero_targets():
    p, _ = ring_params(m=2)
    x = near_states(p, 500)
    sigma = float(p.sigma)
    gains, report = mf.fit_gains(p.centers, SCALE, sigma, x, np.zeros((500, 1)), ridge=1e-8)
    assert np.all(gains == 0.0) and report["rel_rms"] == 0.0 and report["rms"] == 0.0
    _, report = mf.fit_gains(p.centers, SCALE, sigma, x, np.sin(x[:, :1]), ridge=1e-6)
    assert 0.0 < report["rel_rms"] < 0.1


def test_state_jacobian_matches_central_differences():
    p, _ = ring_params(m=2)
    for x in near_states(p, 3):
        jac = np.asarray(_jac(p, x))
        assert jac.shape == (2, N_STATE)
        h = 1e-6 / SCALE
        fd = np.stack(
            [
                (_act(p, x + h[k] * e) - _act(p, x - h[k] * e)) / (2 * h[k])
                for k, e in enumerate(np.eye(N_STATE))
            ],
            axis=1,
        )
        assert rel_err(jac, fd) < 1e-7
        np.testing.assert_allclose(jac, _jac_rev(p, x), rtol=1e-12)


def test_gain_jacobian_matches_differences_and_autodiff():
    p, _ = ring_params(m=2)
    rng = np.random.default_rng(7)
    x = near_states(p, 1)[0]
    jac = np.asarray(mf.action_gain_jacobian(p, x))
    assert jac.shape == (2, 75, N_STATE + 1, 2)
    auto = jax.jacrev(lambda g: mf.action(p._replace(gains=g), x))(p.gains)
    np.testing.assert_allclose(jac, auto, rtol=1e-12, atol=1e-15)
    for _ in range(3):
        v = rng.normal(size=p.gains.shape)
        h = 1e-4
        fd = (
            _act(p._replace(gains=p.gains + h * v), x) - _act(p._replace(gains=p.gains - h * v), x)
        ) / (2 * h)
        assert rel_err(np.einsum("jikl,ikl->j", jac, v), fd) < 1e-7


def test_derivatives_primal_and_gradient_agree_with_action():
    """The derivative rule (custom_jvp) differentiates eq. 3 in another written form:
    its primal output is :func:`action`'s bit for bit, and its reverse-mode gradient in
    every parameter matches central differences of :func:`action` itself."""
    p, _ = ring_params(m=2)
    rng = np.random.default_rng(3)
    for x in near_states(p, 3):
        value, pullback = jax.vjp(mf.action, p, jnp.asarray(x))
        np.testing.assert_array_equal(value, mf.action(p, jnp.asarray(x)))
        primal, _ = jax.jvp(mf.action, (p, jnp.asarray(x)), (p, jnp.ones_like(x)))
        np.testing.assert_array_equal(primal, mf.action(p, jnp.asarray(x)))
        cot = jnp.array([1.0, -0.5])
        g_params, g_x = pullback(cot)
        for name in ("centers", "gains", "scale", "sigma"):
            v = rng.normal(size=np.shape(getattr(p, name)))
            h = 1e-6 * max(1.0, float(np.max(np.abs(getattr(p, name)))))

            def moved(t, name=name, v=v):
                return p._replace(**{name: getattr(p, name) + t * v})

            fd = (_act(moved(h), x) - _act(moved(-h), x)) @ np.asarray(cot) / (2 * h)
            ad = float(np.sum(np.asarray(getattr(g_params, name)) * v))
            assert abs(ad - fd) <= 1e-6 * max(abs(fd), 1e-3), name
        np.testing.assert_allclose(g_x, np.asarray(cot) @ np.asarray(_jac(p, x)), rtol=1e-10)


def test_jit_and_vmap_equal_eager():
    p, _ = ring_params(m=2)
    states = np.concatenate([near_states(p, 8), far_states(p, 4)])
    eager = np.stack([mf.action(p, x) for x in states])
    batched = jax.jit(jax.vmap(mf.action, (None, 0)))(p, states)
    # batched, the PE sums are matrix products that round in another order; 1e3 scaled
    # units from every PE, eq. 3 amplifies the log-weights' rounding (eps sigma |y| |z|)
    assert rel_err(batched[:8], eager[:8]) < 1e-13
    assert rel_err(batched[8:], eager[8:]) < 1e-10
    np.testing.assert_allclose(
        jax.jit(mf.features)(p, states[0]), mf.features(p, states[0]), rtol=1e-13
    )
    grads = jax.vmap(jax.grad(lambda x: mf.action(p, x)[0]))(states[:8])
    jac = np.stack([_jac(p, x)[0] for x in states[:8]])
    np.testing.assert_allclose(grads, jac, rtol=1e-10)


# --- construction -----------------------------------------------------------------------


@pytest.mark.parametrize("n_rings", [1, 20], ids=["ring", "composite"])
def test_action_prepared_is_action(n_rings):
    """Eq. 3 from the prepared terms: the same action to round-off, near and far from
    the PEs, with action's derivatives (in x, and in the gains through prepare)."""
    p = ring_params(m=2)[0] if n_rings == 1 else stacked(n_rings, m=2)[0]
    prep = mf.prepare(p)
    near, far = near_states(p, 100), far_states(p, 20)
    assert rel_err(_prepared(prep, near), _dense(p, near)) < 1e-12
    for x in far:  # 1e3 scaled units away: the log-weights round at ~eps sigma |y| |z|
        assert rel_err(_prepared(prep, x[None])[0], _act(p, x)) < 1e-9
    x = jnp.asarray(near[0])
    assert rel_err(jax.jacfwd(mf.action_prepared, argnums=1)(prep, x), _jac(p, x)) < 1e-13
    assert rel_err(jax.jacrev(mf.action_prepared, argnums=1)(prep, x), _jac_rev(p, x)) < 1e-13
    grad = jax.grad(lambda g: mf.action_prepared(mf.prepare(p._replace(gains=g)), x)[0])(
        p.gains)
    assert rel_err(grad, mf.action_gain_jacobian(p, x)[0]) < 1e-12
    # tangents in the gains and the state together (the pathwise gradient's), and in the
    # centers (the general rule), as action's
    rng = np.random.default_rng(5)
    g_dot, x_dot = rng.normal(size=p.gains.shape), rng.normal(size=x.shape)
    c_dot = rng.normal(size=p.centers.shape)
    for f, dots in (
        (lambda g, c, y: mf.action_prepared(mf.prepare(p._replace(gains=g)), y),
         (g_dot, 0.0 * c_dot, x_dot)),
        (lambda g, c, y: mf.action_prepared(mf.prepare(p._replace(gains=g, centers=c)), y),
         (g_dot, c_dot, x_dot))):
        tangent = jax.jit(lambda *d, f=f: jax.jvp(f, (p.gains, p.centers, x), d)[1])(*dots)
        expected = jax.jit(lambda *d: jax.jvp(
            lambda g, c, y: mf.action(p._replace(gains=g, centers=c), y),
            (p.gains, p.centers, x), d)[1])(*dots)
        assert rel_err(tangent, expected) < 1e-12
    # the simulator's hook: a rollout of action evaluates action_prepared
    policy, params = simulate.prepared_policy(mf.action, p)
    assert policy is mf.action_prepared and rel_err(params.offsets, prep.offsets) == 0.0
    zero = simulate.ZeroPolicy(2)
    other = simulate.prepared_policy(zero, p)  # any other policy is left as it is
    assert other[0] is zero and other[1] is p


def test_sigma_rule_is_met_tightly():
    cycle = closed_cycle(N_STATE)
    centers = mf.place_centers(cycle, 75, SCALE)
    sigma, share = mf.choose_sigma(centers, SCALE, cycle)
    p = mf.make_params(centers, np.zeros((75, N_STATE + 1, 1)), SCALE, sigma)
    assert mf.max_share(p, cycle) == pytest.approx(share, rel=1e-12)
    assert 0.4 - 1e-6 < share <= 0.4
    assert mf.max_share(p._replace(sigma=p.sigma * 1.001), cycle) > 0.4
    sigma2, share2 = mf.choose_sigma(centers, SCALE, cycle, max_share=0.6)
    assert sigma2 > sigma and share2 <= 0.6


def test_place_centers_even_arclength():
    th = np.linspace(0.0, 2.0 * np.pi, 4000, endpoint=False)
    scale = np.array([2.0, 0.5])
    cycle = np.stack([np.cos(th) / scale[0], np.sin(th) / scale[1]], axis=1)
    c = mf.place_centers(cycle, 16, scale)
    z = c * scale
    np.testing.assert_allclose(c[0], cycle[0])
    np.testing.assert_allclose(np.linalg.norm(z, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(
        np.arctan2(z[:, 1], z[:, 0]) % (2 * np.pi), np.arange(16) * 2 * np.pi / 16, atol=1e-6
    )
    half = mf.place_centers(cycle[:2001], 5, scale, closed=False)
    np.testing.assert_allclose(half[[0, -1]], cycle[[0, 2000]], atol=1e-12)
    angles = np.arange(5) * np.pi / 4
    np.testing.assert_allclose(
        half * scale, np.stack([np.cos(angles), np.sin(angles)], 1), atol=1e-6
    )


# --- fast evaluation --------------------------------------------------------------------


@pytest.fixture(scope="module", params=[1, 20, 80], ids=["N75", "N1500", "N6000"])
def composite(request):
    if request.param == 1:
        p, _ = ring_params(m=2)
        ring_id = np.zeros(75, dtype=int)
    else:
        p, ring_id = stacked(request.param, m=2)
    return p, ring_id, mf.build_fast_index(p, ring_id)


def test_action_fast_matches_dense(composite):
    p, _, index = composite
    near, far = near_states(p, 200), far_states(p, 40)
    states = np.concatenate([near, far])  # one batch mixing both kinds of state
    dense = np.asarray(_dense(p, states))
    fast, levels = (np.asarray(a) for a in _fast_and_level(index, states))
    err = np.max(np.abs(fast - dense), axis=1) / np.max(np.abs(dense), axis=1)
    assert err.max() < 1e-9
    # near the PEs the bound holds at the first level; far from them it falls back
    assert np.all(levels[:200] == 0) and np.all(levels[200:] == len(index.candidates))
    # the work is local: a fraction of N for composites
    k, s = index.candidates[0].shape[1], index.tile_pe.shape[1]
    assert k * s <= (len(p.centers) if len(p.centers) == 75 else 0.5 * len(p.centers))


@jax.jit
def _fast_derivatives(index: mf.FastIndex, x: jax.Array) -> tuple:
    """du/dx forward and reverse, and du_0/dG, of action_fast."""

    def of_gains(g):
        return mf.action_fast(index._replace(params=index.params._replace(gains=g)), x)[0]

    return (
        jax.jacfwd(mf.action_fast, argnums=1)(index, x),
        jax.jacrev(mf.action_fast, argnums=1)(index, x),
        jax.grad(of_gains)(index.params.gains),
    )


def test_action_fast_derivatives_match_dense():
    p, ring_id = stacked(20, m=2)
    index = mf.build_fast_index(p, ring_id)
    for x in (near_states(p, 1, seed=9)[0], far_states(p, 1)[0]):
        fwd, rev, grad = _fast_derivatives(index, x)
        dense_jac = _jac(p, x)
        assert rel_err(fwd, dense_jac) < 1e-7 and rel_err(rev, dense_jac) < 1e-7
        assert rel_err(grad, mf.action_gain_jacobian(p, x)[0]) < 1e-7
    x = near_states(p, 1, seed=10)[0]
    assert rel_err(jax.jit(mf.action_fast)(index, x), _act(p, x)) < 1e-9


def test_action_fast_with_one_ring_selected():
    p, ring_id = stacked(20, m=1)
    masked = p._replace(log_prior=jnp.where(ring_id == 7, 0.0, mf.MASKED_LOG_PRIOR))
    index = mf.build_fast_index(masked, ring_id)
    assert float(index.n_masked) == 19 * 75
    states = near_states(
        mf.make_params(p.centers[ring_id == 7], p.gains[ring_id == 7], SCALE, p.sigma), 200
    )
    fast, levels = _fast_and_level(index, states)
    assert rel_err(fast, _dense(masked, states)) < 1e-9
    assert np.all(np.asarray(levels) == 0)


def test_action_fast_batching_rules(monkeypatch):
    p, _ = ring_params(m=2)
    index = mf.build_fast_index(p)
    states = np.concatenate([near_states(p, 12), far_states(p, 4)])
    dense = np.asarray(_dense(p, states))
    # nested vmap, and a batch of indices (e.g. a population of policies)
    nested = jax.jit(jax.vmap(jax.vmap(mf.action_fast, (None, 0)), (None, 0)))
    assert rel_err(nested(index, states.reshape(4, 4, -1)).reshape(16, -1), dense) < 1e-9
    stacked_index = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), index)
    pair = jax.vmap(mf.action_fast)(stacked_index, states[[0, -1]])
    assert rel_err(pair, dense[[0, -1]]) < 1e-9
    # the vectorized rule used off CPU (while-loop retries), exercised here on CPU
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    vectorized = jax.jit(jax.vmap(lambda i, x: mf.action_fast(i, x), (None, 0)))
    assert rel_err(vectorized(index, states), dense) < 1e-9
