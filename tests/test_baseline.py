"""The RL baseline's command: a few hundred steps of PPO and SAC train, save arrays only,
walk the experiment's trial terrains, resume and refuse another configuration."""

import json
import os

import numpy as np
import pytest

from manifold_control import cli

pytest.importorskip("stable_baselines3")


def _run(argv, capsys):
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_a_short_training_is_saved_and_scored_on_the_trial_terrains(algo, tmp_path, capsys):
    out = tmp_path / algo
    argv = ["baseline", algo, "--model", "compass", "--budget-seconds", "3", "--seed", "1",
            "--envs", "4", "--eval-terrains", "2", "--out", str(out), "--json", "--quiet"]
    rc, stdout, err = _run(argv, capsys)
    assert rc == 0, err
    s = json.loads(stdout)
    assert set(s["trials"]) == {"round_trip", "descent"}
    for kind in s["trials"].values():
        assert kind["n"] == 2 and 0.0 <= kind["success_rate"] <= 1.0
        assert sum(kind["outcomes"].values()) == 2 and kind["mean_distance"] > 0.0
    assert 3.0 <= s["simulated_seconds"] <= 30.0 and s["env_steps"] >= 300
    assert s["trial_first_seed"] == 1000 and s["config"]["algo"] == algo
    with np.load(out / "policy.npz", allow_pickle=False) as z:  # arrays only
        meta = json.loads(bytes(z["metadata"]).decode())
        params = [k for k in z.files if k.startswith("param/")]
        assert meta["schema"] == 1 and meta["action_scale"] == 20.0 and params
        assert all(list(z[k].shape) == meta["parameters"][k[6:]] for k in params)
    assert (out / "learning_curve.png").stat().st_size > 5000
    # the saved arrays are the policy: rebuilt, it scores the terrains as the trained one
    from manifold_control.experiments import baseline

    meta, policy = baseline.load_policy(str(out / "policy.npz"))
    config = baseline.BaselineConfig(**s["config"])
    assert baseline.score_policy(policy, config, meta["action_scale"],
                                 deterministic=True) == s["trials"]
    assert baseline.score_policy(policy, config, meta["action_scale"],
                                 deterministic=False) == s["trials_stochastic"]
    rc, again, _ = _run(argv, capsys)  # finished: the same summary, nothing retrained
    assert rc == 0 and json.loads(again) == s
    rc, _, err = _run([*argv[:5], "4", *argv[6:]], capsys)
    assert rc == 2 and "another configuration" in err and err.count("\n") == 1


def test_a_stopped_ppo_training_resumes_exactly(tmp_path, monkeypatch):
    """Checkpointed at every rollout, stopped after the first and rerun, PPO ends with the
    very policy and learning curve of a training never stopped, and of one never
    checkpointed at all; so does one scored along the way (``score_at``)."""
    from dataclasses import replace

    from manifold_control.experiments import baseline

    config = baseline.BaselineConfig(model="compass", budget_seconds=5.0, seed=2, n_envs=4,
                                     eval_terrains=1)

    def stop_after_first_checkpoint(out, config):
        real = baseline._checkpoint

        def checkpoint_then_stop(*args):
            real(*args)
            raise KeyboardInterrupt

        monkeypatch.setattr(baseline, "_checkpoint", checkpoint_then_stop)
        with pytest.raises(KeyboardInterrupt):
            baseline.run(out, config, progress=False)
        monkeypatch.setattr(baseline, "_checkpoint", real)
        assert os.path.exists(os.path.join(out, baseline.CHECKPOINT))
        assert not os.path.exists(os.path.join(out, "summary.json"))

    def train(name, rollouts, stop=False, config=config):
        monkeypatch.setattr(baseline, "CHECKPOINT_ROLLOUTS", rollouts)
        out = str(tmp_path / name)
        if stop:
            stop_after_first_checkpoint(out, config)
        summary = baseline.run(out, config, progress=False)
        with np.load(tmp_path / name / "policy.npz", allow_pickle=False) as z:
            params = {k: z[k] for k in z.files if k.startswith("param/")}
        return summary, params

    once, p_once = train("once", 100)
    kept, p_kept = train("kept", 1)
    resumed, p_resumed = train("resumed", 1, stop=True)
    for summary, params in ((kept, p_kept), (resumed, p_resumed)):
        assert params.keys() == p_once.keys()
        assert all(np.array_equal(params[k], p_once[k]) for k in params)
        assert not (tmp_path / "kept" / baseline.CHECKPOINT).exists()  # removed at the end
        for key in ("trials", "trials_stochastic", "simulated_seconds", "env_steps",
                    "episodes"):
            assert summary[key] == once[key], key

    # scored along the way (``score_at``), the policy after the first rollout past 2
    # simulated seconds is saved and scored, once also when stopped and resumed, and the
    # training ends as it would have without the scoring
    scored_config = replace(config, score_at=(2.0,))
    for name, stop in (("scored", False), ("scored-resumed", True)):
        scored, p_scored = train(name, 1, stop=stop, config=scored_config)
        assert all(np.array_equal(p_scored[k], p_once[k]) for k in p_once)
        for key in ("trials", "trials_stochastic", "simulated_seconds", "env_steps",
                    "episodes"):
            assert scored[key] == once[key], key
        [mark] = scored["milestones"]
        assert mark["budget_seconds"] == 2.0 and 200 <= mark["env_steps"] < once["env_steps"]
        assert mark["simulated_seconds"] == pytest.approx(mark["env_steps"] * 0.01)
        meta, policy = baseline.load_policy(str(tmp_path / name / mark["policy"]))
        assert baseline.score_policy(policy, scored_config, meta["action_scale"],
                                     deterministic=True) == mark["trials"]
        assert json.loads((tmp_path / name / baseline.MILESTONES).read_text()) == [mark]
    # a milestone added when a stopped training is rerun is scored if the training has
    # not reached it (the first rollout ends at 4.8 s), and refused if it has
    stop_after_first_checkpoint(str(tmp_path / "extended"), replace(config, score_at=(1.0,)))
    with pytest.raises(baseline.InputError, match="past it already"):
        baseline.run(str(tmp_path / "extended"), replace(config, score_at=(1.0, 2.0)),
                     progress=False)
    extended = baseline.run(str(tmp_path / "extended"), replace(config, score_at=(1.0, 4.9)),
                            progress=False)
    assert [m["budget_seconds"] for m in extended["milestones"]] == [1.0, 4.9]
    assert extended["milestones"][1]["env_steps"] == once["env_steps"]
    for key in ("trials", "simulated_seconds", "env_steps", "episodes"):
        assert extended[key] == once[key], key
    with pytest.raises(baseline.InputError, match="another configuration"):
        baseline.run(str(tmp_path / "scored"), replace(config, score_at=(4.9,)),
                     progress=False)
    with pytest.raises(baseline.InputError, match="is finished"):
        baseline.run(str(tmp_path / "once"), scored_config, progress=False)
    with pytest.raises(baseline.InputError, match="between 0 and"):
        baseline.run(str(tmp_path / "bad"), replace(config, score_at=(5.0,)), progress=False)
    with pytest.raises(baseline.InputError, match="only a PPO"):
        baseline.run(str(tmp_path / "bad"), replace(config, algo="sac", score_at=(1.0,)),
                     progress=False)
