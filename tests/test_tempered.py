"""Tests of the ring-tempered composite (control/tempered.py) and its choice on the
validation terrains (engine.choose_beta)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_manifold import near_states, stacked

from manifold_control import simulate
from manifold_control.control import files, tempered
from manifold_control.control import manifold as mf
from manifold_control.errors import InputError
from manifold_control.experiments import compass, engine


def by_rings(params: mf.ManifoldParams, ring_id: np.ndarray, beta: float, x) -> np.ndarray:
    """The module docstring's formula written out ring by ring: each ring's own eq. 3 and
    its summed weight ``W_r`` (log-sum-exp of eq. 2's log-weights)."""
    lw = np.asarray(mf.log_weights(params, jnp.asarray(x)))
    rings = np.unique(ring_id)
    log_w = np.array([np.logaddexp.reduce(lw[ring_id == r]) for r in rings])
    share = np.exp(beta * (log_w - log_w.max()))
    share /= share.sum()
    own = [np.asarray(mf.action(jax.tree_util.tree_map(
        lambda a, r=r: a[ring_id == r] if np.ndim(a) and a.shape[0] == ring_id.size else a,
        params), jnp.asarray(x))) for r in rings]
    return np.einsum("r,rm->m", share, np.stack(own))


@pytest.fixture(scope="module")
def composite():
    params, ring_id = stacked(3, m=2)
    return params, ring_id


def test_beta_one_is_eq_3(composite):
    params, ring_id = composite
    tp = tempered.make(params, ring_id, 1.0)
    far = np.asarray(params.centers[0]) + 50.0 / np.asarray(params.scale)
    for x in [*near_states(params, 8), far]:
        got, want = tempered.action(tp, jnp.asarray(x)), mf.action(params, jnp.asarray(x))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("beta", [0.5, 2.0, 3.0])
def test_tempered_action_is_the_ring_by_ring_formula(composite, beta):
    params, ring_id = composite
    tp = tempered.make(params, ring_id, beta)
    for x in near_states(params, 6, seed=5):
        np.testing.assert_allclose(tempered.action(tp, jnp.asarray(x)),
                                   by_rings(params, ring_id, beta, x), rtol=1e-9, atol=1e-11)


def test_a_large_beta_gives_the_heaviest_ring_alone(composite):
    params, ring_id = composite
    x = np.asarray(params.centers[ring_id == 1][10])  # on a PE of ring 1
    lw = np.asarray(mf.log_weights(params, jnp.asarray(x)))
    heaviest = max(range(3), key=lambda r: np.logaddexp.reduce(lw[ring_id == r]))
    alone = jax.tree_util.tree_map(
        lambda a: a[ring_id == heaviest] if np.ndim(a) and a.shape[0] == ring_id.size else a,
        params)
    np.testing.assert_allclose(tempered.action(tempered.make(params, ring_id, 200.0),
                                               jnp.asarray(x)),
                               mf.action(alone, jnp.asarray(x)), rtol=1e-8, atol=1e-10)


def test_the_state_jacobian_matches_central_differences(composite):
    params, ring_id = composite
    tp = tempered.make(params, ring_id, 2.0)
    x = jnp.asarray(near_states(params, 1, seed=9)[0])
    jac = np.asarray(jax.jacfwd(lambda y: tempered.action(tp, y))(x))
    h = 1e-6
    fd = np.stack([(tempered.action(tp, x.at[k].add(h)) - tempered.action(tp, x.at[k].add(-h)))
                   / (2 * h) for k in range(x.size)], axis=-1)
    np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-7)


def test_rollouts_take_the_prepared_form(composite):
    params, ring_id = composite
    tp = tempered.make(params, ring_id, 2.0)
    fn, prepared = simulate.prepared_policy(tempered.action, tp)
    assert fn is tempered.action_prepared
    x = jnp.asarray(near_states(params, 1, seed=3)[0])
    np.testing.assert_allclose(fn(prepared, x), tempered.action(tp, x), rtol=1e-14)


def test_a_composite_file_carries_its_beta(tmp_path, composite):
    params, ring_id = composite
    rings = [{"ring_id": r, "incline": -0.05, "iteration": r} for r in range(3)]
    files.save_controller(tmp_path / "c.npz", params, walker="compass", kind="composite",
                          rings=rings, ring_id=ring_id, info={"ring_beta": 2.0})
    stored = files.load_controller(tmp_path / "c.npz")
    policy, tp = files.policy_of(stored)
    assert policy is tempered.action and float(tp.beta) == 2.0
    plain = files.policy_of(stored, 1.0)
    assert plain[0] is mf.action and plain[1] is stored.params
    for bad in (-1.0, 0.0, True, "2"):
        with pytest.raises(files.ControllerFileError, match="ring_beta"):
            files.save_controller(tmp_path / "bad.npz", params, walker="compass",
                                  kind="composite", rings=rings, ring_id=ring_id,
                                  info={"ring_beta": bad})
    assert not (tmp_path / "bad.npz").exists()


def test_the_beta_rule_keeps_eq_3_unless_another_crosses_more():
    assert engine.choose_beta({1.0: 50, 1.5: 50, 2.0: 49}) == 1.0
    assert engine.choose_beta({1.0: 40, 1.5: 44, 2.0: 52, 3.0: 52}) == 2.0
    assert engine.choose_beta({1.0: 40, 3.0: 41, 2.0: 41}) == 2.0


def test_compass_configurations_of_beta():
    assert compass.CompassConfig().composite_betas == (1.5, 2.0, 3.0)
    assert compass.CompassConfig.paper().composite_betas == ()
    with pytest.raises(InputError, match="composite_betas"):
        compass.CompassConfig(composite_betas=(2.0, -1.0))


def test_the_compass_summary_records_the_ring_temperature():
    assert compass._ring_beta({"chosen": ["a", "b"]}) == {"ring_beta": 1.0}
    tried = {"1": 50, "1.5": 54, "2": 56}
    assert compass._ring_beta({"ring_beta": 2.0, "ring_beta_validation": tried}) == {
        "ring_beta": 2.0, "ring_beta_validation": tried}
