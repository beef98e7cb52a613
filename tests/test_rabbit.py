"""RABBIT (walkers/rabbit.py): physics invariants and an independent NumPy model."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import manifold_control  # noqa: F401  (float64 before jax)
from manifold_control.walkers import base
from manifold_control.walkers.rabbit import Rabbit, RabbitParams

TAC = Rabbit()
ROBOT = Rabbit(RabbitParams.robot())
#: complex-step size: derivatives exact to rounding, no subtractive cancellation
CSTEP = 1e-30


@pytest.fixture
def rng():
    """A fresh seeded generator per test, so results do not depend on test order."""
    return np.random.default_rng(2003)


@pytest.fixture(scope="module")
def post_impact():
    """TAC.default_state(), compiled: op-by-op it would cost seconds of tracing."""
    return jax.jit(TAC.default_state)()


def random_states(rng, n):
    """States near walking postures: legs down, knees bent, torso near upright."""
    q = np.column_stack(
        [
            np.pi + rng.uniform(-0.6, 0.6, n),
            np.pi + rng.uniform(-0.6, 0.6, n),
            rng.uniform(-1.2, 0.0, n),
            rng.uniform(-1.2, 0.0, n),
            rng.uniform(-0.4, 0.4, n),
        ]
    )
    return np.concatenate([q, rng.normal(0.0, 1.5, (n, 5))], axis=1)


# --- an independent model: rigid-body velocity propagation in NumPy ------------------
def _e(a):
    return np.array([-np.sin(a), np.cos(a)])


def _perp(w, r):
    """ω × r for a planar rotation rate ω (scalar) and vector r (2,)."""
    return w * np.array([-r[1], r[0]])


def numpy_links(p: RabbitParams, q, qd):
    """Per link (stance tibia, stance femur, torso, swing femur, swing tibia): mass, inertia
    about the COM, COM height, COM velocity (2,), angular rate; velocities by ω × r from the
    pinned stance foot, joint by joint."""
    q31, q32, q41, q42, q1 = q
    d31, d32, d41, d42, d1 = qd
    inertia = {
        "torso": p.torso_inertia,
        "femur": p.femur_inertia,
        "tibia": p.tibia_inertia,
    }
    if p.inertia_about == "joint":
        for link in inertia:
            inertia[link] -= getattr(p, f"{link}_mass") * getattr(p, f"{link}_com") ** 2
    a = [q31 + q41 + q1, q31 + q1, q1, q32 + q1, q32 + q42 + q1]
    w = [d31 + d41 + d1, d31 + d1, d1, d32 + d1, d32 + d42 + d1]
    # stance leg, walked from the foot upward: tibia first
    knee1 = -p.tibia_length * _e(a[0])
    v_knee1 = _perp(w[0], knee1)
    hip = knee1 - p.femur_length * _e(a[1])
    v_hip = v_knee1 + _perp(w[1], hip - knee1)
    knee2 = hip + p.femur_length * _e(a[3])
    v_knee2 = v_hip + _perp(w[3], knee2 - hip)
    # each COM: (reference point, its velocity, offset from it, link angle index, kind)
    com_of = [
        (knee1, v_knee1, p.tibia_com * _e(a[0]), 0, "tibia"),
        (hip, v_hip, p.femur_com * _e(a[1]), 1, "femur"),
        (hip, v_hip, p.torso_com * _e(a[2]), 2, "torso"),
        (hip, v_hip, p.femur_com * _e(a[3]), 3, "femur"),
        (knee2, v_knee2, p.tibia_com * _e(a[4]), 4, "tibia"),
    ]
    return [
        (getattr(p, f"{kind}_mass"), inertia[kind], (ref + r)[1], v + _perp(w[k], r), w[k])
        for ref, v, r, k, kind in com_of
    ]


def numpy_kinetic(p, q, qd):
    links = numpy_links(p, q, qd)
    # v @ v, not |v|²: it stays analytic for the complex step
    return sum(0.5 * m * (v @ v) + 0.5 * i * w * w for m, i, _, v, w in links)


def numpy_potential(p, q):
    return p.gravity * sum(m * y for m, _, y, _, _ in numpy_links(p, q, np.zeros(5)))


def numpy_mass_matrix(p, q):
    """D by polarization of the (quadratic in q̇) kinetic energy."""
    eye = np.eye(5)
    t = [numpy_kinetic(p, q, e) for e in eye]
    d = np.empty((5, 5), dtype=np.result_type(q, float))
    for i in range(5):
        for j in range(5):
            d[i, j] = 2 * t[i] if i == j else numpy_kinetic(p, q, eye[i] + eye[j]) - t[i] - t[j]
    return d


def complex_step(fn, q):
    """∂fn/∂q_k stacked on the last axis, by the complex-step method."""
    return np.stack([fn(q + 1j * CSTEP * e).imag / CSTEP for e in np.eye(5)], axis=-1)


def rabbit_terms(walker, x):
    """D(q) and C q̇ + G of a walker at a state, compiled per walker."""
    return walker.mass_matrix(x[:5]), walker.bias(x[:5], x[5:])


@pytest.mark.parametrize("walker", [TAC, ROBOT], ids=["tac", "robot"])
def test_mass_matrix_gravity_and_bias_match_independent_model(rng, walker):
    states = random_states(rng, 4)
    p = walker.params
    ds, hs = jax.jit(jax.vmap(rabbit_terms, (None, 0)), static_argnums=0)(walker, states)
    for x, d, h in zip(states, ds, hs, strict=True):
        q, qd = x[:5], x[5:]
        np.testing.assert_allclose(d, numpy_mass_matrix(p, q), rtol=0, atol=1e-10)
        gravity = complex_step(functools.partial(numpy_potential, p), q)
        dd = complex_step(functools.partial(numpy_mass_matrix, p), q)  # [i, j, k] = ∂D_ij/∂q_k
        coriolis = np.einsum("ijk,j,k->i", dd, qd, qd) - 0.5 * np.einsum("jki,j,k->i", dd, qd, qd)
        np.testing.assert_allclose(h, coriolis + gravity, rtol=0, atol=1e-10)


@pytest.mark.parametrize("walker", [TAC, ROBOT], ids=["tac", "robot"])
def test_mass_matrix_symmetric_positive_definite(rng, walker):
    ds = jax.jit(jax.vmap(walker.mass_matrix))(random_states(rng, 32)[:, :5])
    np.testing.assert_allclose(ds, np.swapaxes(ds, 1, 2), rtol=0, atol=1e-13)
    assert np.all(np.linalg.eigvalsh(ds) > 1e-3)


def test_inertia_readings():
    """Set A's inertias are about the proximal joint, Set B's about the COM.

    Turning only the swing tibia (knee fixed in space) gives D[3, 3] = inertia about the
    knee; turning only the torso about the still hip, q̇ = (-1, -1, 0, 0, 1), gives
    q̇ᵀ D q̇ = inertia about the hip.
    """
    torso_only = jnp.array([-1.0, -1.0, 0.0, 0.0, 1.0])
    q = jnp.array([3.3, 2.9, -0.4, -0.7, -0.1])
    for walker in (TAC, ROBOT):
        p = walker.params
        d = jax.jit(walker.mass_matrix)(q)
        if p.inertia_about == "joint":
            tibia_about_knee, torso_about_hip = p.tibia_inertia, p.torso_inertia
        else:
            tibia_about_knee = p.tibia_inertia + p.tibia_mass * p.tibia_com**2
            torso_about_hip = p.torso_inertia + p.torso_mass * p.torso_com**2
        np.testing.assert_allclose(d[3, 3], tibia_about_knee, rtol=1e-14)
        np.testing.assert_allclose(torso_only @ d @ torso_only, torso_about_hip, rtol=1e-14)
    np.testing.assert_allclose(TAC.params.tibia_inertia, 0.93)
    np.testing.assert_allclose(
        TAC.params.com_inertias, (2.22 - 0.8, 1.08 - 6.8 * 0.163**2, 0.93 - 3.2 * 0.128**2)
    )
    assert ROBOT.params.com_inertias == (1.33, 0.47, 0.20)


def test_kinematics_conventions():
    """Straight legs hanging down and the torso up: hip at 0.8 m, torso top above it."""
    standing = jnp.array([np.pi, np.pi, 0.0, 0.0, 0.0] + [0.0] * 5)
    points = TAC.link_points(standing)
    np.testing.assert_allclose(points[2], [0.0, 0.8], atol=1e-15)
    np.testing.assert_allclose(points[3], [0.0, 0.8 + 0.625], atol=1e-15)
    np.testing.assert_allclose(points[6], [0.0, 0.0], atol=1e-15)
    # the swing-foot height formula of the reference (Grizzle's convention)
    q31, q32, q41, q42, q1 = np.array([3.4, 2.9, -0.3, -0.5, -0.1])
    x = jnp.array([q31, q32, q41, q42, q1] + [0.0] * 5)
    height = (
        0.4 * np.cos(q32 + q1)
        - 0.4 * np.cos(q31 + q1)
        - 0.4 * np.cos(q31 + q41 + q1)
        + 0.4 * np.cos(q32 + q42 + q1)
    )
    np.testing.assert_allclose(TAC.swing_foot(x)[1], height, atol=1e-15)
    # a swing femur past the vertical (q32 + q1 > π) puts the swing foot ahead, toward +x
    assert TAC.swing_foot(jnp.array([np.pi, np.pi + 0.3, 0, 0, 0] + [0.0] * 5))[0] > 0
    hip, velocity = TAC.hip(jnp.concatenate([x[:5], jnp.array([0.3, -0.2, 0.5, 0.1, 0.4])]))
    np.testing.assert_allclose(hip, TAC.link_points(x)[2], atol=1e-15)
    h = 1e-6
    qd = jnp.array([0.3, -0.2, 0.5, 0.1, 0.4])
    fd = (TAC.hip(x.at[:5].add(h * qd))[0] - TAC.hip(x.at[:5].add(-h * qd))[0]) / (2 * h)
    np.testing.assert_allclose(velocity, fd, atol=1e-8)


def rk4_swing(walker, x, u, dt, steps):
    """Fixed-step classical Runge-Kutta of the single-support dynamics."""

    def step(_, x):
        k1 = walker.dynamics(x, u)
        k2 = walker.dynamics(x + 0.5 * dt * k1, u)
        k3 = walker.dynamics(x + 0.5 * dt * k2, u)
        k4 = walker.dynamics(x + dt * k3, u)
        return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    return jax.lax.fori_loop(0, steps, step, x)


def test_energy_conserved_in_unactuated_swing(rng, post_impact):
    x0 = post_impact + jnp.concatenate([jnp.zeros(5), rng.normal(0.0, 0.3, 5)])
    x1 = jax.jit(rk4_swing, static_argnums=(0, 3, 4))(TAC, x0, jnp.zeros(4), 5e-4, 1000)
    assert np.max(np.abs(x1 - x0)) > 0.1  # it did move
    e0, e1 = TAC.energy(x0), TAC.energy(x1)
    assert abs(e1 - e0) / abs(e0) < 1e-9


def test_energy_rate_equals_actuator_power(rng):
    """dE/dt = uᵀ Bᵀ q̇ = Σ torque × joint rate along the actuated dynamics."""
    states, torques = random_states(rng, 8), rng.normal(0.0, 50.0, (8, 4))

    def rate(x, u):
        return jax.jvp(TAC.energy, (x,), (TAC.dynamics(x, u),))[1]

    rates = jax.jit(jax.vmap(rate))(states, torques)
    np.testing.assert_allclose(
        rates, np.sum(torques * states[:, 5:9], axis=1), rtol=1e-10, atol=1e-9
    )


def pre_impact_states(rng, post_impact, n):
    """Both feet on the ground (the default post-impact pose relabeled), random rates."""
    q = TAC.relabel(post_impact)[:5]
    qd = rng.normal(0.0, 1.0, (n, 5)) + np.array([-0.9, 0.0, 0.0, 0.0, 0.0])
    return np.concatenate([np.tile(q, (n, 1)), qd], axis=1)


def swing_foot_velocity(x):
    """Velocity (2,) of the swing foot relative to the (pinned) stance foot."""
    return jax.jvp(TAC.swing_foot, (x,), (jnp.concatenate([x[5:], jnp.zeros(5)]),))[1]


def swing_foot_at(q):
    """Swing-foot position (2,) relative to the stance foot, from the angles q (5,)."""
    return TAC.swing_foot(jnp.concatenate([q, jnp.zeros(5)]))


def impact_terms(x):
    """Everything the impact tests check, for one pre-impact state."""
    chain, q = TAC.chain, x[:5]
    ext = chain.extended()
    qd_e, impulse = chain.impact(q, x[5:], swing_foot_at)
    q_e = jnp.concatenate([q, jnp.zeros(2)])
    foot = swing_foot_at(q)
    x_plus = TAC.reset(x)
    momenta = jnp.stack(
        [
            chain.angular_momentum(q, x[5:], foot),
            ext.angular_momentum(q_e, qd_e, foot),
            chain.angular_momentum(x_plus[:5], x_plus[5:], jnp.zeros(2)),
        ]
    )
    return dict(
        # the old stance foot's velocity plus the swing foot's relative to it
        new_foot_velocity=qd_e[5:] + jax.jvp(swing_foot_at, (q,), (qd_e[:5],))[1],
        momenta=momenta,
        linear_jump=ext.mass_matrix(q_e)[5:] @ (qd_e - jnp.concatenate([x[5:], jnp.zeros(2)])),
        impulse=impulse,
        old_foot_velocity=swing_foot_velocity(x_plus),
        qd_e=qd_e,
        report=TAC.impact_report(x),
        energies=jnp.stack([TAC.energy(x), TAC.energy(x_plus)]),
    )


def test_impact_physics(rng, post_impact):
    xs = pre_impact_states(rng, post_impact, 6)
    np.testing.assert_allclose(jax.vmap(TAC.swing_foot)(xs)[:, 1], 0.0, atol=1e-15)
    t = jax.jit(jax.vmap(impact_terms))(xs)
    # the new stance foot neither slips nor rebounds, before relabeling
    np.testing.assert_allclose(t["new_foot_velocity"], 0.0, atol=1e-12)
    # angular momentum about the new stance foot is unchanged, before and after relabeling
    momenta = t["momenta"]
    np.testing.assert_allclose(momenta[:, 1], momenta[:, 0], rtol=0, atol=1e-10)
    np.testing.assert_allclose(momenta[:, 2], momenta[:, 0], rtol=0, atol=1e-10)
    # the impulse is the jump of linear momentum; the report gives it in ground axes
    impulse, report = t["impulse"], t["report"]
    np.testing.assert_allclose(t["linear_jump"], impulse, atol=1e-10)
    np.testing.assert_allclose(report.impulse, impulse, atol=1e-15)
    np.testing.assert_allclose(report.friction_ratio, np.abs(impulse[:, 0] / impulse[:, 1]))
    # the lifting foot's velocity is the old stance foot's, also seen from the new one
    np.testing.assert_allclose(report.lift_velocity, t["qd_e"][:, 6], atol=1e-15)
    np.testing.assert_allclose(t["old_foot_velocity"], t["qd_e"][:, 5:], atol=1e-12)
    # an inelastic impact loses energy
    assert np.all(t["energies"][:, 1] < t["energies"][:, 0])


def test_default_state_is_a_clean_heel_strike(post_impact):
    x = post_impact
    pre_positions = TAC.relabel(x)[:5]
    foot = TAC.swing_foot(jnp.concatenate([pre_positions, jnp.zeros(5)]))
    np.testing.assert_allclose(foot, [0.39, 0.0], atol=1e-12)
    # after impact the old stance foot (now the swing foot) lifts and the hip moves on
    assert swing_foot_velocity(x)[1] > 0.0
    assert TAC.hip(x)[1][0] > 0.0
    assert TAC.fall(x, TAC.hip(x)[0][1]) == base.RUNNING


def test_relabel_is_an_involution_and_mirrors_the_figure(rng):
    for x in random_states(rng, 3):
        np.testing.assert_array_equal(TAC.relabel(TAC.relabel(x)), x)
        # seen from the new stance foot the stick figure is the same, walked backwards
        old, new = TAC.link_points(x), TAC.link_points(TAC.relabel(x))
        np.testing.assert_allclose(new, old[::-1] - old[-1], atol=1e-14)


def test_ground_reaction():
    """Standing still on straight legs with gravity-balancing torques: the weight."""
    standing = jnp.array([np.pi, np.pi, 0.0, 0.0, 0.0] + [0.0] * 5)
    phi = 0.1

    @jax.jit
    def terms(x):
        u = TAC.bias(x[:5], x[5:])[:4]
        return TAC.dynamics(x, u), TAC.ground_reaction(x, u), TAC.ground_reaction(x, u, phi)

    acceleration, flat, inclined = terms(standing)
    np.testing.assert_allclose(acceleration, 0.0, atol=1e-12)
    weight = 9.81 * (20.0 + 2 * 6.8 + 2 * 3.2)
    np.testing.assert_allclose(flat, [0.0, weight], atol=1e-10)
    # on an incline the same force splits into tangential and normal parts
    np.testing.assert_allclose(inclined, [weight * np.sin(phi), weight * np.cos(phi)], atol=1e-10)


def test_input_matrix():
    np.testing.assert_array_equal(TAC.input_matrix(), np.vstack([np.eye(4), np.zeros((1, 4))]))


def test_armed_and_fall(post_impact):
    x = post_impact
    assert not TAC.armed(x)
    assert TAC.armed(TAC.relabel(x))
    clearance = TAC.hip(x)[0][1]
    assert TAC.fall(x, 0.39) == base.FALL
    assert TAC.fall(x.at[4].set(-1.1), clearance) == base.FALL
    assert TAC.fall(x.at[3].set(0.31), clearance) == base.FALL
    assert TAC.fall(x.at[3].set(0.29), clearance) == base.RUNNING
    # moving the hip backward while it is behind the stance foot
    assert TAC.fall(x.at[5:].multiply(-1.0), clearance) == base.BACKWARDS


def test_jit_and_vmap_match_eager(rng):
    xs, us = random_states(rng, 3), rng.normal(0.0, 20.0, (3, 4))

    def step(x, u):
        return TAC.dynamics(x, u), TAC.reset(x)

    eager = step(xs[1], us[1])
    for result in (
        jax.jit(step)(xs[1], us[1]),
        jax.tree.map(lambda a: a[1], jax.jit(jax.vmap(step))(xs, us)),
    ):
        for got, want in zip(result, eager, strict=True):
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_walker_is_a_static_argument(post_impact):
    twin = Rabbit(RabbitParams())
    assert twin == TAC and hash(twin) == hash(TAC) and hash(ROBOT) != hash(TAC)
    energy = jax.jit(lambda w, x: w.energy(x), static_argnums=0)
    x = post_impact
    np.testing.assert_allclose(energy(twin, x), energy(TAC, x), rtol=1e-15)
    assert TAC.n_state == 10 and TAC.n_control == 4 and TAC.name == "rabbit"


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"torso_mass": -1.0}, "torso_mass must be > 0"),
        ({"femur_length": 0.0}, "femur_length must be > 0"),
        ({"tibia_com": 0.5}, r"tibia_com must lie in \[0, tibia_length"),
        ({"femur_inertia": 0.1}, "femur_inertia must give a positive inertia about the centre"),
        ({"inertia_about": "hip"}, "inertia_about must be one of"),
        ({"gravity": float("nan")}, "gravity must be a finite number"),
        ({"gravity": -9.81}, "gravity must be > 0"),
    ],
)
def test_validate_rejects_non_physical_parameters(change, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(RabbitParams(), **change).validate()
    with pytest.raises(ValueError, match=message):
        Rabbit(dataclasses.replace(RabbitParams(), **change)).validate()


def test_validate_accepts_both_sets_and_checks_thresholds():
    TAC.validate()
    ROBOT.validate()
    with pytest.raises(ValueError, match="min_hip_height must be > 0"):
        Rabbit(min_hip_height=0.0).validate()
    with pytest.raises(ValueError, match="max_knee_hyperextension"):
        Rabbit(max_knee_hyperextension=-0.1).validate()


def test_eq8_reward_forms(rng):
    from manifold_control.learning import rewards

    walker = Rabbit()
    x = jnp.asarray(rng.standard_normal(walker.n_state))
    u = jnp.array([60.0, -30.0, 20.0, 10.0])
    v = float(walker.hip(x)[1][0])
    uu = 60.0**2 + 30.0**2 + 20.0**2 + 10.0**2
    # the default reading: u_max a torque, (|u| / u_max)^6 / 6
    torque = rewards.RabbitReward()
    assert float(torque(walker, x, u)) == pytest.approx(10 * v - (uu / 120.0**2) ** 3 / 6)
    # as typeset: u.u divided by u_max itself
    printed = rewards.RabbitReward(form="printed")
    assert float(printed(walker, x, u)) == pytest.approx(10 * v - (uu / 120.0) ** 3 / 6)
    with pytest.raises(ValueError, match="eq. 8 form"):
        rewards.RabbitReward(form="cubic")
