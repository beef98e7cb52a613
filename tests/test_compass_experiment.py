"""The compass experiment end to end on a tiny configuration: files, resume, search."""

import dataclasses
import json
import os
import shutil

import numpy as np
import pytest

from manifold_control.control import files
from manifold_control.experiments import compass
from manifold_control.learning import random_search, rewards


@pytest.fixture(scope="module")
def quick_run(quick_compass_run):
    """The session's quick compass run (tests/conftest.py)."""
    return quick_compass_run


def test_quick_run_writes_every_file(quick_run):
    out, summary = quick_run
    for name in ("config.json", "composite.npz", "summary.json", "trials.json", "log.txt",
                 "fig2_rough_terrain.png", "fig4_margins.png", "fig5_manifolds.png",
                 "rough_success.png", "rough_terrain.gif", "rough_terrain.json"):
        path = os.path.join(out, name)
        assert os.path.getsize(path) > 0, name
    rings = sorted(os.listdir(os.path.join(out, "rings")))
    assert rings == ["ring_down_01.npz", "ring_down_02.npz", "ring_start.npz",
                     "ring_up_01.npz"]
    comp = files.load_controller(os.path.join(out, "composite.npz"), walker="compass")
    assert comp.kind == "composite" and len(comp.rings) == 4
    assert comp.params.centers.shape[0] == 4 * 16
    on_disk = json.load(open(os.path.join(out, "summary.json")))
    assert on_disk["rings"][0]["name"] == "ring_start"
    start = on_disk["rings"][0]
    assert start["margins"]["lower"] < -0.07 and -0.04 < start["margins"]["upper"] < -0.02
    assert start["stable"] and start["multipliers"][0] < 1
    for ring in on_disk["rings"]:
        m = ring["margins"]
        if m["lower"] is None:  # a ring that fails its own incline says how
            assert m["lower_outcome"] in ("fall", "backwards", "no_impact", "diverged")
        else:
            assert m["lower"] <= ring["incline"] <= m["upper"]
    assert set(on_disk["wall_s"]) >= {"shaping", "measure", "rough_terrain", "total"}
    assert {"composite", "passive", "ring_start"} <= set(on_disk["rough_terrain_stats"])
    # the initial ring is the zero policy exactly, so it walks as the passive walker does
    ring0 = files.load_controller(os.path.join(out, "rings", "ring_start.npz"))
    assert not np.any(np.asarray(ring0.params.gains))
    stats = on_disk["rough_terrain_stats"]
    assert stats["passive"] == stats["ring_start"]
    # the descents (the paper's 0 -> extreme) are walked by the same controllers
    descents = on_disk["rough_terrain_descent_stats"]
    assert set(descents) == set(stats)
    assert all(d["n"] == compass.CompassConfig.quick().trials.terrains
               for d in descents.values())


def test_profile_accounts_for_the_compilations(quick_run):
    out, summary = quick_run
    prof = json.load(open(os.path.join(out, "profile.json")))
    assert prof["schema"] == 1
    assert {"initial_ring", "shaping", "measure", "rough_terrain"} <= set(prof["phases"])
    total = prof["total"]
    # the run compiles its programs (or reads them back from the test run's cache)
    assert total["compiles"] + total["cache_hits"] > 10
    # (compile and trace seconds are summed over threads: no bound by the wall time)
    assert total["compile_s"] + total["cache_saved_s"] > 0 and total["trace_s"] > 0
    assert total["wall_s"] == pytest.approx(summary["wall_s"]["total"], rel=0.05)
    for phase in prof["phases"].values():
        assert phase["other_s"] >= 0 and phase["compiles"] >= 0
    # the simulated seconds of experience: the search's rollouts (3 starts x 20 steps of
    # ~0.4 s per candidate) and the trials' walks, every phase's inside the total
    phases = prof["phases"]
    assert phases["shaping"]["simulated_s"] > 100 and phases["rough_terrain"]["simulated_s"] > 10
    assert sum(p["simulated_s"] for p in phases.values()) == pytest.approx(
        total["simulated_s"], rel=1e-9)


def test_reproduce_profile_prints_the_table(quick_run, tmp_path, capsys):
    from manifold_control import cli

    out, summary = quick_run
    copy = str(tmp_path / "copy")
    shutil.copytree(out, copy)
    # the finished run resumes from its pieces; --profile prints this part's table
    assert cli.main(["reproduce", "compass", "--quick", "--out", copy, "--profile",
                     "--quiet", "--json"]) == 0
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert lines[0].split()[:3] == ["phase", "wall", "s"] and lines[-1].startswith("total")
    assert json.loads(captured.out)["coverage"] == summary["coverage"]
    assert json.load(open(os.path.join(copy, "profile.json")))["schema"] == 1


def test_resume_reaches_the_same_result(quick_run, tmp_path):
    out, summary = quick_run
    # a run interrupted after two rings: only those files survive
    partial = str(tmp_path / "partial")
    os.makedirs(os.path.join(partial, "rings"))
    for name in ("config.json",):
        with open(os.path.join(out, name)) as src, open(os.path.join(partial, name), "w") as dst:
            dst.write(src.read())
    for name in ("ring_start.npz", "ring_down_01.npz"):
        with open(os.path.join(out, "rings", name), "rb") as src:
            data = src.read()
        with open(os.path.join(partial, "rings", name), "wb") as dst:
            dst.write(data)
    resumed = compass.run(partial, compass.CompassConfig.quick(), progress=False)
    for a, b in zip(summary["rings"], resumed["rings"], strict=True):
        assert a["name"] == b["name"]
        assert a["margins"]["lower"] == b["margins"]["lower"]
        assert a["margins"]["upper"] == b["margins"]["upper"]
    for name in ("ring_down_02.npz", "ring_up_01.npz"):
        x = files.load_controller(os.path.join(out, "rings", name))
        y = files.load_controller(os.path.join(partial, "rings", name))
        np.testing.assert_array_equal(np.asarray(x.params.gains), np.asarray(y.params.gains))


def test_a_different_configuration_is_refused(quick_run):
    out, _ = quick_run
    import dataclasses

    from manifold_control.errors import InputError

    with pytest.raises(InputError, match="different configuration"):
        compass.run(out, dataclasses.replace(compass.CompassConfig.quick(), seed=5),
                    progress=False)


def test_adoption_only_ever_increases_the_value(quick_run):
    out, _ = quick_run
    stored = files.load_controller(os.path.join(out, "rings", "ring_start.npz"))
    info = stored.metadata["info"]
    cfg = compass.CompassConfig.quick().search
    res = random_search.improve(compass.CompassGait(), rewards.ProgressReward(), stored.params,
                                np.asarray(info["start_state"]), incline=-0.06, seed=3,
                                config=cfg, dt=5e-3)
    history = (res.initial_value,) + res.history
    assert all(b > a for a, b in zip(history, history[1:], strict=False))
    assert res.value == history[-1]
    # the adopted gains really have the reported value
    again = random_search.evaluate(compass.CompassGait(), rewards.ProgressReward(),
                                   stored.params._replace(gains=res.gains),
                                   np.asarray(info["start_state"]), incline=-0.06, config=cfg,
                                   dt=5e-3)
    assert again == pytest.approx(res.value, abs=1e-9)


def test_incline_offsets_average_the_value_over_inclines(quick_run):
    out, _ = quick_run
    stored = files.load_controller(os.path.join(out, "rings", "ring_start.npz"))
    x0 = np.asarray(stored.metadata["info"]["start_state"])
    base = compass.CompassConfig.quick().search
    walker, reward = compass.CompassGait(), rewards.ProgressReward()
    single = [random_search.evaluate(walker, reward, stored.params, x0, incline=phi,
                                     config=base, dt=5e-3) for phi in (-0.07, -0.05)]
    spread = dataclasses.replace(base, incline_offsets=(-0.02, 0.0))
    both = random_search.evaluate(walker, reward, stored.params, x0, incline=-0.05,
                                  config=spread, dt=5e-3)
    assert single[0] != pytest.approx(single[1])
    assert both == pytest.approx(np.mean(single), abs=1e-9)


def test_perturbed_starts_average_the_value_over_start_states(quick_run):
    """starts=3 (the experiment's default) values a candidate from the ring's start state
    and two perturbed copies: the mean of the three single-start values."""
    out, _ = quick_run
    stored = files.load_controller(os.path.join(out, "rings", "ring_start.npz"))
    x0 = np.asarray(stored.metadata["info"]["start_state"])
    assert compass.CompassConfig().search.starts == 3
    three = dataclasses.replace(compass.CompassConfig.quick().search, starts=3)
    one = dataclasses.replace(three, starts=1)
    walker, reward = compass.CompassGait(), rewards.ProgressReward()
    starts = random_search._start_states(x0, np.asarray(stored.params.scale), three)
    assert starts.shape == (3, 4) and np.all(starts[0] == x0) and np.all(starts[1] != x0)
    single = [random_search.evaluate(walker, reward, stored.params, s, incline=-0.05,
                                     config=one, dt=5e-3) for s in starts]
    mean = random_search.evaluate(walker, reward, stored.params, x0, incline=-0.05,
                                  config=three, dt=5e-3)
    assert single[0] != pytest.approx(single[1])
    assert mean == pytest.approx(np.mean(single), abs=1e-9)


def test_ring_gains_stay_moderate_with_the_default_ridge(quick_run):
    """The ridge keeps each PE's local policy near its action: no large cancelling gains."""
    out, _ = quick_run
    for name in ("ring_down_01", "ring_down_02", "ring_up_01"):
        stored = files.load_controller(os.path.join(out, "rings", f"{name}.npz"))
        gains = np.asarray(stored.params.gains)
        assert stored.metadata["info"]["relocation_rel_rms"] < 0.05
        assert np.abs(gains[:, 0, :]).max() < 20.0


def test_steadiness_from_skips_the_first_steps():
    """The steadiness penalty sums the post-impact jumps from step ``steadiness_from`` on."""
    from types import SimpleNamespace

    x0 = np.zeros((1, 2))
    posts = np.array([[[1.0, 0.0], [1.0, 2.0], [1.0, 2.0], [np.nan, np.nan]]])
    res = SimpleNamespace(x0=x0, impacts=SimpleNamespace(x_post=posts))
    scale = np.array([1.0, 0.5])
    assert random_search._unsteadiness(res, scale) == pytest.approx(1.0 + 1.0)
    assert random_search._unsteadiness(res, scale, 1) == pytest.approx(1.0)
    assert random_search._unsteadiness(res, scale, 2) == pytest.approx(0.0)


def test_quick_run_measures_the_mfpt_of_its_controllers(quick_run):
    """The MFPT phase: every controller on both stated terrains, four on every sigma, each
    a Monte Carlo estimate within its stride budget, cached, ranked, and the figure."""
    from manifold_control.analysis import markov

    out, summary = quick_run
    m = summary["mfpt"]
    cfg = compass.CompassConfig.quick()
    # the initial ring is the zero policy exactly: the passive walker's row is its row
    assert m["aliases"] == {"passive": "ring_start"}
    rings = [r["name"] for r in summary["rings"]]
    assert m["controllers"] == rings + ["composite"]
    assert set(m["terrains"]) == {"iid", "walk"}
    assert m["terrains"]["iid"]["terrain"]["std"] == cfg.mfpt_std
    assert m["terrains"]["walk"]["terrain"]["lo"] == cfg.trials.extreme

    def value(r):
        return (np.inf if r["mfpt"] is None else r["mfpt"], r["ci_low"])

    for table in m["terrains"].values():
        rows = table["rows"]
        assert value(rows[table["best_single"]]) == max(value(rows[n]) for n in rings)
        above = sum(value(rows[n]) > value(rows["composite"]) for n in rings)
        assert table["composite_rank"] == 1 + above
    sigma_rows = m["sigma"]["rows"]
    assert list(sigma_rows) == list(dict.fromkeys(
        ["ring_start", m["terrains"]["iid"]["best_single"], "composite"]))
    rows = [(r, cfg.mfpt.stride_budget) for t in m["terrains"].values()
            for r in t["rows"].values()]
    rows += [(r, cfg.mfpt.sigma_stride_budget) for rs in sigma_rows.values() for r in rs]
    assert all(len(rs) == len(cfg.mfpt.sigmas) for rs in sigma_rows.values())
    for r, budget in rows:
        assert r["method"] == "montecarlo" and r["budget_hit"]
        assert budget <= r["steps"] < budget + cfg.mfpt.walks_at_once
        assert sum(r["outcomes"].values()) == r["walks"]
        assert r["falls"] == r["walks"] - r["outcomes"]["budget"] - r["outcomes"].get("cap", 0)
        est, lo, _ = markov.mfpt_interval(r["falls"], r["steps"])
        assert r["ci_low"] == pytest.approx(lo) and value(r)[0] == pytest.approx(est)
    assert "mfpt_sigma.png" in summary["figures"]
    assert os.path.getsize(os.path.join(out, "mfpt_sigma.png")) > 0
    assert len(os.listdir(os.path.join(out, "measurements", "mfpt"))) == len(rows)


def test_quick_run_reproduces_the_reference_summary(quick_run):
    """The engine's compass spec gives the summary of the original pipeline."""
    from summaries import differences, reference, without_added

    _, summary = quick_run
    ref = reference("compass")
    assert differences(without_added(summary, ref), ref) == []


def test_a_composite_starts_a_slope_from_its_ring_made_for_it(quick_run):
    """The composite file carries each ring's start state; ``start_near`` picks the ring
    trained nearest an incline (what the MFPT phase and ``mfpt`` start from)."""
    from manifold_control.control import files
    from manifold_control.experiments import walking

    out, summary = quick_run
    path = os.path.join(out, "composite.npz")
    for ring in summary["rings"]:
        x0, name = walking.start_near(path, ring["incline"] + 1e-4)
        assert name == ring["name"]
        stored = files.load_controller(os.path.join(out, "rings", f"{name}.npz"))
        np.testing.assert_array_equal(x0, stored.metadata["info"]["start_state"])
    assert walking.start_near(os.path.join(out, "rings", "ring_start.npz"), -0.05) is None
    assert walking.start_near("passive", -0.05) is None
