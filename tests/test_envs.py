"""The Gymnasium environments: Gymnasium's own checker, the physics is the simulator's
(an episode equals one ``simulate.rollout`` under the same torques), terminations and
truncations, seeding, and the terrains the experiments use."""

import math

import gymnasium as gym
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import manifold_control.envs  # noqa: F401  (registers the environments)
from manifold_control import simulate
from manifold_control import terrain as terrain_mod
from manifold_control.envs import SPECS, WalkerEnv
from manifold_control.envs.walker_env import HeldAction
from manifold_control.experiments import compass, rabbit, threelink


def _slope(incline, length=4.0, tiles=4):
    return terrain_mod.TileTerrain(
        tuple(terrain_mod.Tile(length / tiles, incline) for _ in range(tiles)), runup=0.0)


@pytest.mark.parametrize("model", sorted(SPECS))
def test_gymnasium_checks_every_environment(model):
    env = gym.make(SPECS[model].env_id, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    obs, info = env.reset(seed=3)
    assert obs.shape == env.observation_space.shape and obs.dtype == np.float64
    assert env.action_space.high[0] == SPECS[model].torque_limit
    frame = env.render()
    assert frame.shape == (256, 480, 3) and frame.dtype == np.uint8 and frame.std() > 0


@pytest.mark.parametrize("model, torque", [("compass", 0.3), ("rabbit", 0.0)])
def test_an_episode_is_the_simulators_rollout(model, torque):
    """Held torques, period after period, give the trajectory of one rollout under the
    same torques, to round-off (the pieces end on the step grid)."""
    ground = _slope(-0.05)
    env = WalkerEnv(model, terrain=ground)
    obs, _ = env.reset(seed=0)
    u = np.full(env.action_space.shape, torque)
    states = [obs]
    for _ in range(250):
        obs, _, terminated, truncated, info = env.step(u)
        states.append(obs)
        if terminated or truncated:
            break
    k = len(states) - 1
    res = simulate.rollout(env.walker, HeldAction(env.walker.n_control), jnp.asarray(u),
                           states[0], ground=ground.to_arrays(), seconds=k * env.control_period,
                           foot0=jnp.array([ground.start_x, 0.0]),
                           options=simulate.SimOptions(dt=env.dt))
    assert simulate.outcome_name(res.outcome) in ("success", info["outcome"])
    np.testing.assert_allclose(states[-1], np.asarray(res.x), rtol=1e-10, atol=1e-12)
    assert info["steps"] == int(res.n_impacts) >= (model == "compass")  # compass: impacts
    assert math.isclose(info["time"], float(res.time), abs_tol=1e-12)


def test_falls_terminate_with_the_penalty_and_the_end_truncates():
    env = WalkerEnv("compass", terrain=_slope(-0.0525, length=2.5), fall_penalty=7.0)
    env.reset(seed=0)
    total, steps = 0.0, 0
    while True:  # the passive gait walks down its own slope to the end
        _, reward, terminated, truncated, info = env.step(np.zeros(1))
        total, steps = total + reward, steps + 1
        if terminated or truncated:
            break
    assert truncated and not terminated and info["outcome"] == "success"
    assert info["distance"] >= 2.5 and info["steps"] >= 4 and total > 2.0
    env = WalkerEnv("compass", terrain=_slope(0.1), fall_penalty=7.0)  # uphill: it fails
    env.reset(seed=0)
    for _ in range(1000):
        _, reward, terminated, truncated, info = env.step(np.zeros(1))
        if terminated or truncated:
            break
    assert terminated and info["outcome"] in ("fall", "backwards") and reward < -6.0
    env = WalkerEnv("compass", terrain=_slope(-0.0525, length=40.0), time_limit=0.5)
    env.reset(seed=0)
    for _ in range(100):
        *_, terminated, truncated, info = env.step(np.zeros(1))
        if terminated or truncated:
            break
    assert truncated and info["outcome"] == "time_limit" and info["time"] == pytest.approx(0.5)


def test_reset_seeds_the_terrain_and_the_incline_can_be_observed():
    env = WalkerEnv("compass", observe_incline=True)
    env.reset(seed=5)
    first = env.episodes.grounds[0]
    env.reset(seed=5)
    assert env.episodes.grounds[0] == first
    env.reset(seed=6)
    assert env.episodes.grounds[0] != first
    obs, info = env.reset(seed=5, options={"terrain": _slope(-0.02)})
    assert obs.shape == (5,) and obs[-1] == pytest.approx(-0.02) == info["incline"]


def test_the_environments_walk_the_experiments_trial_terrains():
    c = compass.CompassConfig().trials
    assert SPECS["compass"].terrain == {"start": 0.0, "extreme": c.extreme, "step": c.step,
                                        "length_range": (c.min_length, c.max_length)}
    for model, trials in (("rabbit", rabbit.RabbitConfig().trials),
                          ("threelink", threelink.ThreeLinkConfig().trials)):
        assert SPECS[model].terrain == {
            "start": 0.0, "extreme": trials.high, "step": trials.step,
            "waypoints": (trials.high, trials.low, 0.0),
            "length_range": (trials.min_length, trials.max_length)}
    assert SPECS["compass"].reward.effort_weight == compass.CompassConfig().effort_weight
    assert SPECS["threelink"].reward.u_max == threelink.ThreeLinkConfig().u_max


def test_bad_options_are_refused():
    with pytest.raises(ValueError, match="whole number"):
        WalkerEnv("compass", control_period=0.005, dt=0.002)
    with pytest.raises(ValueError, match="render_mode"):
        WalkerEnv("compass", render_mode="human")
    with pytest.raises(KeyError, match="no environment"):
        WalkerEnv("hexapod")


def test_the_vector_environment_steps_every_episode_as_the_plain_one():
    from manifold_control.envs.vector import WalkerVectorEnv

    ground = _slope(-0.0525, length=3.0)
    vec = WalkerVectorEnv("compass", 3, terrain=ground)
    obs, info = vec.reset(seed=0)
    assert obs.shape == (3, 4) and vec.action_space.shape == (3, 1)
    one = WalkerEnv("compass", terrain=ground)
    single, _ = one.reset(seed=0)
    torques = np.array([[0.0], [0.4], [-0.4]])
    for _ in range(120):
        obs, reward, terminated, truncated, info = vec.step(torques)
        single, r, _, _, one_info = one.step(torques[0])
        np.testing.assert_allclose(obs[0], single, rtol=1e-12, atol=1e-13)
        assert reward[0] == pytest.approx(r, rel=1e-12, abs=1e-13)
        # the vector infos: one array per key of the plain env's info, every mask set
        assert set(info) == set(one_info) | {f"_{key}" for key in one_info}
        for key, value in one_info.items():
            expected = value if isinstance(value, str) else pytest.approx(value, rel=1e-12,
                                                                          abs=1e-13)
            assert info[key][0] == expected, key
            assert info[f"_{key}"].all() and info[key].shape == (3,)
    assert info["steps"][0] >= 1


def test_the_vector_environment_restarts_an_ended_episode_on_the_next_step():
    from manifold_control.envs.vector import WalkerVectorEnv

    vec = WalkerVectorEnv("compass", 2, terrain=_slope(0.1))  # uphill: both fail
    first, _ = vec.reset(seed=1)
    for _ in range(1000):
        obs, reward, terminated, truncated, info = vec.step(np.zeros((2, 1)))
        if terminated.any():
            break
    i = int(np.flatnonzero(terminated)[0])
    obs, reward, terminated, truncated, info = vec.step(np.zeros((2, 1)))
    assert reward[i] == 0.0 and not terminated[i] and not truncated[i]
    np.testing.assert_array_equal(obs[i], first[i])
    assert info["time"][i] == 0.0 and info["outcome"][i] == "running"


def test_the_packages_controllers_are_policies_of_the_environments():
    """The HZD controller (held for one RK4 step) walks RABBIT over flat ground in its
    environment as it does in ``walking.walk``; batched observations give batched actions."""
    from manifold_control.envs.policies import FeedbackPolicy, evaluate
    from manifold_control.experiments import walking

    walker, policy, params, x0 = walking.load_named_controller("hzd", "rabbit")
    act = FeedbackPolicy(policy, params, walker.n_state)
    np.testing.assert_allclose(act(x0), np.asarray(policy(params, jnp.asarray(x0))))
    assert act(np.stack([x0, x0])).shape == (2, walker.n_control)
    flat = _slope(0.0, length=3.0)
    env = WalkerEnv("rabbit", control_period=2e-3, dt=2e-3)
    scored = evaluate(env, act, [flat], state=x0)
    assert scored["success_rate"] == 1.0 and scored["episodes"][0]["distance"] >= 3.0
    assert walking.walk(walker, policy, params, x0, flat, record=False).outcome == "success"
    passive = evaluate(WalkerEnv("rabbit"), lambda obs: np.zeros(4), [flat], state=x0)
    assert passive["outcomes"] != {"success": 1}  # unactuated, RABBIT falls


def test_batched_scoring_equals_one_episode_at_a_time():
    """``evaluate`` runs every terrain's episode at once; each equals the plain
    environment's episode on its terrain stepped alone (outcome, steps, distance, return)."""
    from manifold_control.envs.policies import evaluate

    grounds = [terrain_mod.rough(s, **SPECS["compass"].terrain) for s in (3, 4, 5)]
    env = WalkerEnv("compass")

    def act(obs):  # a small feedback torque on the hip, different on every episode
        return -2.0 * np.asarray(obs)[..., 3:4]

    scored = evaluate(env, act, grounds)
    assert scored["n"] == 3
    for ground, row in zip(grounds, scored["episodes"], strict=True):
        obs, info = env.reset(options={"terrain": ground})
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(act(obs))
            total, done = total + reward, terminated or truncated
        assert row["outcome"] == info["outcome"] and row["steps"] == info["steps"]
        assert row["distance"] == pytest.approx(info["distance"], abs=1e-9)
        assert row["return"] == pytest.approx(total, rel=1e-9, abs=1e-9)



def test_walk_mfpt_counts_strides_per_failure_on_the_walk_pieces():
    """``walk_mfpt`` walks the stationary terrain's seeded pieces by ``evaluate`` and
    estimates strides per failure, a walk that reaches its piece's end counting its
    strides without one; each piece starts at the run-up's incline. RABBIT's HZD
    controller (held for one RK4 step, as above) falls on three of four pieces of a walk
    over +-0.2 rad in steps of 0.1, and on none over +-0.1 in steps of 0.05 (``inf``)."""
    from manifold_control import stochastic_terrain as st
    from manifold_control.analysis import markov
    from manifold_control.envs.policies import FeedbackPolicy, evaluate, walk_mfpt
    from manifold_control.experiments import walking

    walker, policy, params, x0 = walking.load_named_controller("hzd", "rabbit")
    act = FeedbackPolicy(policy, params, walker.n_state)
    env = WalkerEnv("rabbit", control_period=2e-3, dt=2e-3)
    walk = st.InclineWalk(lo=-0.2, hi=0.2, step=0.1, length_range=(0.4, 1.2))
    res = walk_mfpt(env, act, walk, terrains=4, tiles=6, first_seed=70, state=x0)
    pieces = [walk.tiles(6, seed=70 + i, start_level=2) for i in range(4)]
    for piece in pieces:  # the walk's realizations from level 0: +-one step apart
        levels = np.array([tile.incline for tile in piece.tiles])
        assert len(levels) == 6 and levels[0] == 0.0 and np.all(np.abs(levels) <= 0.2 + 1e-12)
        np.testing.assert_allclose(np.abs(np.diff(levels)), 0.1, atol=1e-12)
    episodes = evaluate(env, act, pieces, state=x0)["episodes"]
    falls = sum(r["outcome"] == "fall" for r in episodes)
    strides = sum(r["steps"] for r in episodes)
    assert res["outcomes"] == {"success": 1, "fall": 3} and res["falls"] == falls == 3
    assert res["strides"] == strides
    est, lo, hi = markov.mfpt_interval(falls, strides)
    assert (res["mfpt"], res["ci_low"], res["ci_high"]) == (est, lo, hi)
    assert lo < res["mfpt"] == strides / 3 < hi
    gentle = st.InclineWalk(lo=-0.1, hi=0.1, step=0.05, length_range=(0.4, 1.2))
    none = walk_mfpt(env, act, gentle, terrains=4, tiles=6, first_seed=70, state=x0)
    assert none["falls"] == 0 and none["mfpt"] == float("inf") and none["ci_high"] == float("inf")
    assert 0.0 < none["ci_low"] < none["strides"]
