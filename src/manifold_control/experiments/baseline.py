"""The reinforcement-learning baseline: PPO or SAC (Stable-Baselines3) on a walker's
environment, scored on the very trial terrains of ``reproduce``.

``manifold-control baseline ppo --model compass --budget-seconds S --seed N --out DIR``
trains for ``S`` seconds of *simulated* experience (environment steps times the control
period) on the walker's rough-terrain distribution (:mod:`manifold_control.envs`), then
walks the trained policy (deterministic actions) over the experiment's trial terrains
(the same seeds as ``reproduce``) through the environment, and writes:

* ``DIR/policy.npz``: the policy network's weights and a JSON metadata record (schema,
  algorithm, walker, layer sizes, action scale): arrays only, never a pickle;
* ``DIR/summary.json``: success rate and mean distance per trial kind, simulated seconds
  and environment steps used for training, wall time, the configuration;
* ``DIR/learning_curve.png``: the distance walked per training episode against the
  simulated seconds of experience;
* with ``--score-at S1,S2,...`` (PPO): the policy after ``S1``, ``S2``, ... simulated
  seconds of the same training too, saved (``DIR/milestones/policy_S.npz``) and scored on
  the trial terrains (``DIR/milestones.json``, the summary's ``milestones``), so that one
  long training also gives the shorter budgets' results.

Stable-Baselines3 and torch are an extra: ``pip install "manifold-control[rl]"`` (only
``torch==2.13.0`` installs the CPU build on the machines this project is measured on).
Training runs many episodes at once in one batched rollout per step
(:class:`~manifold_control.envs.episodes.Episodes` behind Stable-Baselines3's ``VecEnv``).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass

import numpy as np

from manifold_control import machine
from manifold_control import terrain as terrain_mod
from manifold_control.control import files
from manifold_control.envs import WalkerEnv
from manifold_control.envs.episodes import Episodes, draw_terrain
from manifold_control.envs.policies import evaluate
from manifold_control.errors import InputError
from manifold_control.experiments import config as config_mod
from manifold_control.experiments import registry

SCHEMA = 1
ALGOS = ("ppo", "sac")
#: PPO training writes ``DIR/checkpoint.npz`` after every this many rollouts (16,384 steps
#: each by default), from which a stopped run resumes exactly
CHECKPOINT = "checkpoint.npz"
CHECKPOINT_ROLLOUTS = 8
#: the scored milestones of a training (``score_at``), written as each is reached
MILESTONES = "milestones.json"


@dataclass(frozen=True)
class BaselineConfig:
    """A baseline run: algorithm, walker, budget of simulated seconds, seed, episodes
    trained at once, the control period, how many trial terrains of each kind are
    walked (``None``: all of ``reproduce``'s), and the shorter budgets of simulated
    seconds after which the policy is also saved and scored (PPO only)."""

    algo: str = "ppo"
    model: str = "compass"
    budget_seconds: float = 3600.0
    seed: int = 0
    n_envs: int = 64
    control_period: float = 0.01
    eval_terrains: int | None = None
    score_at: tuple[float, ...] = ()


def _added_milestones(stored: dict, config: BaselineConfig) -> tuple[float, ...] | None:
    """The milestones ``config`` adds to a run directory's ``config.json`` (``()`` when
    it is the same configuration), or ``None`` when it is another one: any other field
    differs, or a stored milestone is left out. A field the file lacks (a directory
    written before the field existed) counts as the field's default. A milestone changes
    nothing in the training (the scoring puts the random generators back), so one can
    be added to a stopped training that has not reached it yet."""
    defaults = json.loads(json.dumps(asdict(BaselineConfig())))
    old, new = {**defaults, **stored}, json.loads(json.dumps(asdict(config)))
    before, after = set(old.pop("score_at")), set(new.pop("score_at"))
    if old != new or not before <= after:
        return None
    return tuple(sorted(after - before))


def _check_milestones(config: BaselineConfig) -> None:
    if not config.score_at:
        return
    if config.algo != "ppo":
        raise InputError(f"--score-at: only a PPO training is scored along the way, "
                         f"not {config.algo}")
    bad = [m for m in config.score_at if not 0.0 < m < config.budget_seconds]
    if bad or len(set(config.score_at)) < len(config.score_at):
        raise InputError(f"--score-at: each budget must be distinct and between 0 and the "
                         f"--budget-seconds {config.budget_seconds:g}, got "
                         f"{_listed(config.score_at)}")


def _listed(budgets) -> str:
    return ",".join(f"{m:g}" for m in budgets)


def _sb3():
    try:
        import stable_baselines3
        import torch  # noqa: F401
    except ImportError:
        raise InputError("the RL baseline needs Stable-Baselines3 and torch: pip install "
                         "\"manifold-control[rl]\"") from None
    return stable_baselines3


def _vec_env(config: BaselineConfig, curve: list):
    """Stable-Baselines3's ``VecEnv`` over one batch of episodes; actions in [-1, 1]
    scaled to the torque bound; every finished episode appended to ``curve`` as
    ``(simulated seconds so far, distance, return)``."""
    from gymnasium import spaces
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv

    class EpisodesVecEnv(VecEnv):
        def __init__(self):
            self.e = Episodes(config.model, config.n_envs, control_period=config.control_period,
                              dt=2e-3, time_limit=60.0, fall_penalty=10.0,
                              observe_incline=False)
            obs = spaces.Box(-np.inf, np.inf, (self.e.n_obs,), np.float32)
            act = spaces.Box(-1.0, 1.0, (self.e.walker.n_control,), np.float32)
            self.render_mode = None
            super().__init__(config.n_envs, obs, act)
            self.rngs = [np.random.default_rng([config.seed, i]) for i in range(self.num_envs)]
            self.returns = np.zeros(self.num_envs)
            self.sim_s = 0.0

        def _obs(self):
            return self.e.observations().astype(np.float32)

        def reset(self):
            for i in range(self.num_envs):
                self.e.begin(i, draw_terrain(self.e.spec, self.rngs[i]))
            self.returns[:] = 0.0
            return self._obs()

        def step_async(self, actions):
            self._actions = np.asarray(actions, dtype=np.float64) * self.e.limit

        def step_wait(self):
            reward, terminated, truncated = self.e.step(self._actions)
            self.sim_s += self.num_envs * config.control_period
            self.returns += reward
            done = terminated | truncated
            infos = [{} for _ in range(self.num_envs)]
            final = self._obs()
            for i in np.flatnonzero(done):
                info = self.e.info(int(i))
                curve.append((self.sim_s, info["distance"], float(self.returns[i])))
                infos[i] = {"terminal_observation": final[i],
                            "TimeLimit.truncated": bool(truncated[i] and not terminated[i]),
                            "episode": {"r": float(self.returns[i]), "l": 0}}
                self.returns[i] = 0.0
                self.e.begin(int(i), draw_terrain(self.e.spec, self.rngs[i]))
            return self._obs(), reward.astype(np.float32), done, infos

        def close(self):
            pass

        def get_attr(self, name, indices=None):
            return [getattr(self, name)] * len(self._get_indices(indices))

        def set_attr(self, name, value, indices=None):
            setattr(self, name, value)

        def env_method(self, name, *args, indices=None, **kwargs):
            return [getattr(self, name)(*args, **kwargs)] * len(self._get_indices(indices))

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * len(self._get_indices(indices))

    return EpisodesVecEnv()


def _progress_bar(bar):
    """A Stable-Baselines3 callback advancing the tqdm ``bar`` by the environment steps."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Bar(BaseCallback):
        def _on_step(self) -> bool:
            bar.update(max(0, min(self.training_env.num_envs, bar.total - bar.n)))
            return True

    return Bar()


def _write_npz_atomic(path: str, meta: dict, arrays: dict[str, np.ndarray]) -> None:
    """``path``: a JSON metadata record and named arrays (never a pickle), atomically."""
    files.write_npz_atomic(path, {
        "metadata": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays},
        compressed=False)


def _checkpoint(path: str, learner, env, curve: list, train_s: float) -> None:
    """Everything PPO's next rollout depends on, as arrays and JSON (``DIR/checkpoint.npz``):
    the policy's and the optimizer's tensors, torch's and numpy's global random states,
    every episode in flight (state, clock, terrain, random generator) and the counters,
    so that a resumed training continues exactly as the uninterrupted one would."""
    import torch

    e = env.e
    arrays = {f"param/{k}": v.detach().cpu().numpy()
              for k, v in learner.policy.state_dict().items()}
    opt = learner.policy.optimizer.state_dict()
    for idx, slot in opt["state"].items():
        for name, value in slot.items():
            arrays[f"opt/{idx}/{name}"] = value.detach().cpu().numpy()
    # Stable-Baselines3's rollout buffer shuffles its mini-batches with numpy's global
    # generator, so its state is part of the training's
    mt = np.random.get_state()  # noqa: NPY002
    arrays |= {"torch_rng": torch.get_rng_state().numpy(), "numpy_rng_keys": mt[1],
               "x": e.x, "foot": e.foot, "t": e.t, "t_last": e.t_last, "steps": e.steps,
               "xs": e._xs, "ys": e._ys, "returns": env.returns,
               "episode_starts": np.asarray(learner._last_episode_starts, dtype=bool)}
    meta = {"schema": SCHEMA, "num_timesteps": int(learner.num_timesteps),
            "n_updates": int(learner._n_updates), "episode_num": int(learner._episode_num),
            "param_groups": opt["param_groups"], "opt_keys": sorted(opt["state"]),
            "numpy_rng": [mt[0], int(mt[2]), int(mt[3]), float(mt[4])],
            "sim_s": env.sim_s, "train_s": train_s, "outcome": list(e.outcome),
            "grounds": [g.to_json() for g in e.grounds],
            "env_rngs": [r.bit_generator.state for r in env.rngs], "curve": curve}
    _write_npz_atomic(path, meta, arrays)


def _restore(path: str, learner, env, curve: list) -> float:
    """Load :func:`_checkpoint`'s file into a freshly built learner and environment;
    returns the wall seconds of training before it."""
    import torch

    with np.load(path, allow_pickle=False) as data:
        meta = json.loads(bytes(data["metadata"]).decode())
        arrays = {k: data[k] for k in data.files if k != "metadata"}
    learner.policy.load_state_dict({k.removeprefix("param/"): torch.as_tensor(v)
                                    for k, v in arrays.items() if k.startswith("param/")})
    opt = {"param_groups": meta["param_groups"], "state": {}}
    for idx in meta["opt_keys"]:
        prefix = f"opt/{idx}/"
        opt["state"][int(idx)] = {k.removeprefix(prefix): torch.as_tensor(v)
                                  for k, v in arrays.items() if k.startswith(prefix)}
    learner.policy.optimizer.load_state_dict(opt)
    torch.set_rng_state(torch.as_tensor(arrays["torch_rng"]))
    name, pos, has_gauss, cached = meta["numpy_rng"]
    np.random.set_state((name, arrays["numpy_rng_keys"], pos, has_gauss, cached))  # noqa: NPY002
    e = env.e
    e.grounds = [terrain_mod.from_json(g) for g in meta["grounds"]]
    e.index_grounds()
    e.x, e.foot, e.t, e.t_last = arrays["x"], arrays["foot"], arrays["t"], arrays["t_last"]
    e.steps, e.outcome = arrays["steps"], np.array(meta["outcome"], dtype=object)
    e._xs, e._ys, e._device_ground = arrays["xs"], arrays["ys"], None
    for r, state in zip(env.rngs, meta["env_rngs"], strict=True):
        r.bit_generator.state = state
    env.returns, env.sim_s = arrays["returns"], float(meta["sim_s"])
    learner.num_timesteps, learner._n_updates = meta["num_timesteps"], meta["n_updates"]
    learner._episode_num = meta["episode_num"]
    learner._last_obs = env._obs()
    learner._last_episode_starts = arrays["episode_starts"]
    curve[:] = [tuple(c) for c in meta["curve"]]
    return float(meta["train_s"])


def _save_policy(path: str, learner, config: BaselineConfig, limit: float) -> None:
    """The policy network's weights (arrays) and metadata (JSON), atomically."""
    state = {k: v.detach().cpu().numpy() for k, v in learner.policy.state_dict().items()}
    meta = {"schema": SCHEMA, "algo": config.algo, "model": config.model,
            "action_scale": limit, "control_period": config.control_period,
            "parameters": {k: list(v.shape) for k, v in state.items()}}
    _write_npz_atomic(path, meta, {f"param/{k}": v for k, v in state.items()})


def load_policy(path: str):
    """``(metadata, policy)`` of a saved ``policy.npz``: the Stable-Baselines3 policy
    network rebuilt from its arrays (``policy.predict(obs, deterministic=...)`` gives
    actions in [-1, 1]; multiply by ``metadata["action_scale"]`` for torques)."""
    _sb3()
    import torch
    from gymnasium import spaces

    from manifold_control import walkers

    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(bytes(z["metadata"]).decode())
        state = {k[len("param/"):]: torch.as_tensor(z[k]) for k in z.files
                 if k.startswith("param/")}
    walker = walkers.get(meta["model"])
    obs = spaces.Box(-np.inf, np.inf, (walker.n_state,), np.float32)
    act = spaces.Box(-1.0, 1.0, (walker.n_control,), np.float32)
    if meta["algo"] == "ppo":
        from stable_baselines3.common.policies import ActorCriticPolicy as Policy
    else:
        from stable_baselines3.sac.policies import SACPolicy as Policy
    policy = Policy(obs, act, lambda _: 0.0)
    policy.load_state_dict(state)
    policy.set_training_mode(False)
    return meta, policy


class _Milestones:
    """The budgets of ``config.score_at`` in environment steps, and those already scored
    (``DIR/milestones.json``, kept across a stopped and resumed training)."""

    def __init__(self, out: str, config: BaselineConfig, limit: float):
        self.out, self.config, self.limit = out, config, limit
        self.path = os.path.join(out, MILESTONES)
        self.done: list[dict] = []
        if config.score_at and os.path.exists(self.path):
            self.done = config_mod.load_json(self.path)
        self.scoring_s = 0.0  # wall seconds spent scoring in this process

    def _pending(self) -> list[tuple[float, int]]:
        scored = {m["budget_seconds"] for m in self.done}
        return sorted((s, int(math.ceil(s / self.config.control_period)))
                      for s in self.config.score_at if s not in scored)

    def next_steps(self) -> int:
        """The environment steps of the next milestone not scored (a large number when
        none is left)."""
        return min((n for _, n in self._pending()), default=2**62)

    def score_reached(self, learner, env) -> None:
        """Save and score the policy for every milestone the training has reached, with
        torch's and numpy's global generators put back afterwards: the training goes on
        as it would have without the scoring."""
        import torch

        reached = [s for s, n in self._pending() if learner.num_timesteps >= n]
        if not reached:
            return
        t0 = time.perf_counter()
        torch_rng, numpy_rng = torch.get_rng_state(), np.random.get_state()  # noqa: NPY002
        os.makedirs(os.path.join(self.out, "milestones"), exist_ok=True)
        for s in reached:
            name = os.path.join("milestones", f"policy_{s:g}.npz")
            _save_policy(os.path.join(self.out, name), learner, self.config, self.limit)
            self.done.append({
                "budget_seconds": s, "env_steps": int(learner.num_timesteps),
                "simulated_seconds": float(env.sim_s), "policy": name,
                "trials": score_policy(learner.policy, self.config, self.limit,
                                       deterministic=True),
                "trials_stochastic": score_policy(learner.policy, self.config, self.limit,
                                                  deterministic=False)})
        self.done.sort(key=lambda m: m["budget_seconds"])
        terrain_mod.write_json_atomic(self.path, self.done)
        torch.set_rng_state(torch_rng)
        np.random.set_state(numpy_rng)  # noqa: NPY002
        self.scoring_s += time.perf_counter() - t0


def score_policy(policy, config: BaselineConfig, limit: float, *,
                 deterministic: bool) -> dict:
    """Per kind of trial terrain of the experiment (``reproduce``'s seeds): success rate,
    outcomes, count and mean distance of ``policy`` (a Stable-Baselines3 policy, actions
    in [-1, 1] times ``limit``) walking through the environment. ``deterministic``: the
    mean action; otherwise actions sampled as in training, from torch's generator seeded
    with the run's seed."""
    import torch

    torch.manual_seed(config.seed)

    def act(obs):
        return policy.predict(np.asarray(obs, np.float32), deterministic=deterministic)[0] \
            * limit

    return score_on_trials(config.model, act, control_period=config.control_period,
                           terrains=config.eval_terrains)


def score_on_trials(model: str, act, *, control_period: float = 0.01,
                    terrains: int | None = None, state=None) -> dict:
    """Per kind of trial terrain of ``model``'s experiment (``reproduce``'s seeds; the
    first ``terrains`` of each, or all): success rate, outcomes, count and mean distance
    of the policy ``act(observations) -> torques`` walking through the environment
    (:func:`~manifold_control.envs.policies.evaluate`), from ``state`` (default: the
    environment's start state)."""
    spec = registry.experiment(model).EXPERIMENT
    env = WalkerEnv(model, control_period=control_period)
    trials = {}
    for kind, grounds in spec.trial_terrains(spec.config_class()).items():
        scored = evaluate(env, act, grounds[:terrains] if terrains else grounds, state=state)
        trials[kind] = {"success_rate": scored["success_rate"],
                        "outcomes": scored["outcomes"], "n": scored["n"],
                        "mean_distance": float(np.mean([r["distance"]
                                                        for r in scored["episodes"]]))}
    return trials


def _learning_curve(path: str, curve: list, config: BaselineConfig) -> None:
    import matplotlib.pyplot as plt

    from manifold_control.viz.figures import save_png

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    if curve:
        t, dist, _ = np.asarray(curve).T
        ax.plot(t, dist, ".", ms=2, alpha=0.4, label="episodes")
        k = max(1, len(dist) // 20)
        smooth = np.convolve(dist, np.ones(k) / k, mode="valid")
        ax.plot(t[k - 1:], smooth, "-", lw=2, label=f"mean of {k}")
        ax.legend(fontsize=8)
    ax.set(xlabel="simulated seconds of experience", ylabel="distance walked (m)",
           title=f"{config.algo.upper()} on {config.model}, seed {config.seed}")
    save_png(fig, path)


def run(out: str, config: BaselineConfig, *, progress: bool = True) -> dict:
    """Train and evaluate the baseline into ``out``; returns the summary. A directory
    that holds this configuration's finished run returns its summary; one of another
    configuration is refused."""
    sb3 = _sb3()
    if config.algo not in ALGOS:
        raise InputError(f"unknown algorithm {config.algo!r} (choose from {', '.join(ALGOS)})")
    _check_milestones(config)
    experiment = registry.experiment(config.model)
    os.makedirs(out, exist_ok=True)
    cfg_path, summary_path = os.path.join(out, "config.json"), os.path.join(out, "summary.json")
    added: tuple[float, ...] = ()
    if os.path.exists(cfg_path):
        with open(cfg_path, encoding="utf-8") as fh:
            added = _added_milestones(json.load(fh), config)
        if added is None:
            raise InputError(f"--out {out}: holds a baseline run of another "
                             "configuration; use another --out")
        if os.path.exists(summary_path):
            if added:
                raise InputError(f"--score-at {_listed(added)}: the run in {out} is "
                                 "finished, so it cannot be scored there any more")
            with open(summary_path, encoding="utf-8") as fh:
                return json.load(fh)
    # one torch thread: on 2 cores beside JAX's threads, two made a 64x64 network's
    # gradient step 16x slower (46 ms against 2.8 ms, mini-batch 64; docs/rl-baseline.md)
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    curve: list = []
    env = _vec_env(config, curve)
    total = int(math.ceil(config.budget_seconds / config.control_period))
    if config.algo == "ppo":
        # a rollout of n_steps per episode per update: 16384 steps in all, at most 256
        # per episode (2048 with 8 episodes, 16384 with 64 or 256 at 64 each), fewer for
        # a small budget; 32 mini-batches per epoch, Stable-Baselines3's ratio (2048 /
        # 64): mini-batches of 64 with 8 episodes, 512 with 64 or more
        n_steps = max(8, min(256, 16384 // config.n_envs, total // config.n_envs) // 8 * 8)
        learner = sb3.PPO("MlpPolicy", env, n_steps=n_steps,
                          batch_size=max(n_steps * config.n_envs // 32, 8),
                          seed=config.seed, device="cpu", verbose=0)
    else:
        learner = sb3.SAC("MlpPolicy", env, seed=config.seed, device="cpu", verbose=0,
                          learning_starts=min(1000, total // 2))
    ckpt = os.path.join(out, CHECKPOINT)
    segment, trained_before = total, 0.0
    if config.algo == "ppo":  # PPO is checkpointed at rollout boundaries (SAC is not)
        segment = CHECKPOINT_ROLLOUTS * n_steps * config.n_envs
        if os.path.exists(ckpt):
            trained_before = _restore(ckpt, learner, env, curve)
    passed = [m for m in added
              if math.ceil(m / config.control_period) <= learner.num_timesteps]
    if passed:
        raise InputError(f"--score-at {_listed(passed)}: the stopped training in {out} is "
                         f"past it already ({learner.num_timesteps} steps)")
    terrain_mod.write_json_atomic(cfg_path, asdict(config))
    marks = _Milestones(out, config, limit=env.e.limit)
    from tqdm import tqdm

    with tqdm(total=total, initial=min(total, learner.num_timesteps), unit="step",
              desc=f"{config.algo} training", unit_scale=True, file=sys.stderr,
              disable=not progress) as bar:
        while learner.num_timesteps < total:
            # each call continues the last one exactly (reset_num_timesteps=False); a
            # milestone ends a call at the first rollout boundary at or past it
            until = min(total, marks.next_steps())
            learner.learn(total_timesteps=min(segment, until - learner.num_timesteps),
                          reset_num_timesteps=False, progress_bar=False,
                          callback=_progress_bar(bar))
            marks.score_reached(learner, env)
            if learner.num_timesteps < total and config.algo == "ppo":
                _checkpoint(ckpt, learner, env, curve, trained_before
                            + time.perf_counter() - t0 - marks.scoring_s)
    # over every part, less the milestones' scoring
    train_s = trained_before + time.perf_counter() - t0 - marks.scoring_s
    limit = env.e.limit
    _save_policy(os.path.join(out, "policy.npz"), learner, config, limit)
    _learning_curve(os.path.join(out, "learning_curve.png"), curve, config)

    trials = score_policy(learner.policy, config, limit, deterministic=True)
    sampled = score_policy(learner.policy, config, limit, deterministic=False)
    summary = {"schema": SCHEMA, "config": asdict(config), "trials": trials,
               "trials_stochastic": sampled,
               "trial_first_seed": experiment.EXPERIMENT.config_class().trials.first_seed,
               "simulated_seconds": float(env.sim_s), "env_steps": int(learner.num_timesteps),
               "episodes": len(curve), "figures": ["learning_curve.png"],
               "platform": machine.describe(),
               "wall_s": {"training": train_s,
                          "total": trained_before + time.perf_counter() - t0}}
    if config.score_at:
        summary["milestones"] = marks.done
    terrain_mod.write_json_atomic(summary_path, summary)
    if os.path.exists(ckpt):  # the finished run needs it no more
        os.remove(ckpt)
    return summary
