"""The RABBIT experiment end to end on a tiny configuration: files, resume, gradient steps."""

import dataclasses
import json
import os
import shutil
import subprocess
import sys

import pytest

from manifold_control.control import files, manifold
from manifold_control.experiments import engine, rabbit, walking


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("run") / "rabbit")
    summary = rabbit.run(out, rabbit.RabbitConfig.quick(), progress=False)
    return out, summary


def test_quick_run_writes_every_file(quick_run):
    out, summary = quick_run
    for name in ("config.json", "composite.npz", "summary.json", "trials.json", "log.txt",
                 "fig3_rough_terrain.png", "fig4_margins.png", "fig5_manifolds.png",
                 "rough_success.png", "rough_terrain.gif", "rough_terrain.json"):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    assert sorted(os.listdir(os.path.join(out, "rings"))) == [
        "iter_00.npz", "iter_01.npz", "iter_02.npz"]
    assert sorted(os.listdir(os.path.join(out, "measurements"))) == [
        "composite.json", "hzd.json", "iter_00.json", "iter_01.json", "iter_02.json"]
    comp = files.load_controller(os.path.join(out, "composite.npz"), walker="rabbit")
    # the paper's composite: the iterations whose margins cover the most of the terrain
    cfg = rabbit.RabbitConfig.quick()
    measured = [json.load(open(os.path.join(out, "measurements", f"iter_0{k}.json")))
                for k in range(3)]
    chosen = engine.choose_composite(measured, cfg.trials.low, cfg.trials.high, 2)
    assert comp.kind == "composite" and len(comp.rings) == 2
    assert summary["composite"]["rings"] == chosen
    assert comp.params.centers.shape == (2 * 40, 10)
    on_disk = json.load(open(os.path.join(out, "summary.json")))
    assert on_disk["composite"]["rings"] == summary["composite"]["rings"]
    assert on_disk["anchor"] is None
    assert set(on_disk["rough_terrain_stats"]) == {"composite", "hzd", "iter_00", "iter_01",
                                                   "iter_02"}
    for phase in ("initial_ring", "shaping", "measure", "rough_terrain", "figures", "total"):
        assert on_disk["wall_s"][phase] > 0


def test_initial_ring_approximates_the_hzd_controller(quick_run):
    _, summary = quick_run
    ring0 = summary["initial_ring"]
    assert ring0["n_pe"] == 40
    assert ring0["mean_spacing"] == pytest.approx(0.3, rel=0.05)
    # a coarse 40-PE ring still walks on its own incline, at a cost near the HZD's
    assert ring0["margins"]["lower"] is not None
    assert 0.5 < ring0["cost_ratio_to_hzd"] < 2.0
    assert summary["hzd"]["multipliers"][0] < 1.0


def test_an_anchor_run_composes_the_anchor_and_its_best_partner(quick_run, tmp_path):
    out, _ = quick_run
    # the quick run's rings and measurements, composed the other way (--anchor)
    anchored = str(tmp_path / "anchored")
    os.makedirs(os.path.join(anchored, "measurements"))
    shutil.copytree(os.path.join(out, "rings"), os.path.join(anchored, "rings"))
    for k in range(3):
        shutil.copy(os.path.join(out, "measurements", f"iter_0{k}.json"),
                    os.path.join(anchored, "measurements"))
    shutil.copy(os.path.join(out, "measurements", "hzd.json"),
                os.path.join(anchored, "measurements"))
    cfg = dataclasses.replace(rabbit.RabbitConfig.quick(), anchor_incline=-0.025)
    summary = rabbit.run(anchored, cfg, progress=False)
    ring0 = files.load_controller(os.path.join(anchored, "rings", "iter_00.npz"),
                                  walker="rabbit")
    anchor = files.load_controller(os.path.join(anchored, "rings", "anchor.npz"),
                                   walker="rabbit")
    assert summary["anchor"]["incline"] == -0.025
    # composable with the initial ring (same M and sigma); the quick run fixes its PE
    # count (the default keeps the initial ring's spacing: tests/test_ring.py)
    assert (anchor.params.scale == ring0.params.scale).all()
    assert float(anchor.params.sigma) == float(ring0.params.sigma)
    assert anchor.params.centers.shape == (40, 10)
    # it walks on its own incline, and approximates the HZD torques there (40 PEs at
    # spacing 0.3 are coarse: 26% rms along the cycle)
    assert summary["anchor"]["margins"]["lower"] is not None
    assert anchor.metadata["info"]["fit_rel_rms"] < 0.5
    # the partner: of the last 2 iterations, the one whose composite with the anchor
    # crosses the most validation terrains (ties: the later one)
    assert sorted(os.listdir(os.path.join(anchored, "measurements", "partners"))) == [
        "iter_01.json", "iter_02.json"]
    crossed = summary["composite"]["candidates"]
    best = max(sorted(crossed), key=lambda name: (crossed[name], name))
    assert summary["composite"]["rings"] == ["anchor", best]
    comp = files.load_controller(os.path.join(anchored, "composite.npz"), walker="rabbit")
    assert comp.params.centers.shape == (2 * 40, 10)
    assert "anchor" in summary["rough_terrain_stats"]


def test_every_gradient_step_increases_the_value(quick_run):
    _, summary = quick_run
    steps = summary["iterations"][1:]
    assert [it["iteration"] for it in steps] == [1, 2]
    for it in steps:
        # the probe: central differences of V along the step's direction (the unit
        # gradient) are positive and equal |grad|
        assert it["fd_slope"] > 0
        assert it["fd_slope"] == pytest.approx(it["grad_norm"], rel=1e-3)
        assert it["value_after_step"] > it["value"]
        # the step is 0.1% of |G|
        assert it["step_norm"] == pytest.approx(1e-3 * it["gain_norm"], rel=1e-9)
        assert it["incline"] == pytest.approx(0.003 * it["iteration"])
    assert summary["every_step_increased_value"]
    assert summary["shaping_stopped"] is None


def test_a_resumed_run_reaches_the_same_result(quick_run, tmp_path):
    out, summary = quick_run
    partial = str(tmp_path / "rabbit")
    shutil.copytree(out, partial)
    # an interruption after iteration 1: iteration 2 and everything after it are lost
    for rel in ("rings/iter_02.npz", "measurements/iter_02.json", "measurements/composite.json",
                "composite.npz", "trials.json", "summary.json"):
        os.remove(os.path.join(partial, rel))
    again = rabbit.run(partial, rabbit.RabbitConfig.quick(), progress=False)
    for a, b in zip(summary["iterations"], again["iterations"], strict=True):
        for key in ("value", "value_after_step", "grad_norm", "relocation_rel_rms"):
            if a[key] is None:  # the initial ring took no gradient step
                assert b[key] is None, key
            else:
                assert a[key] == pytest.approx(b[key], rel=1e-9, abs=1e-12), key
        assert a["margins"] == b["margins"]
    assert again["composite"]["rings"] == summary["composite"]["rings"]
    assert again["rough_terrain_stats"] == summary["rough_terrain_stats"]


def test_composite_choice_covers_the_terrain_range():
    def m(name, it, lo, hi):
        return {"name": name, "iteration": it, "margins": {"lower": lo, "upper": hi}}

    measured = [m("iter_00", 0, -0.2, 0.0), m("iter_01", 1, -0.1, 0.05),
                m("iter_02", 2, 0.0, 0.1), m("iter_03", 3, 0.05, 0.2),
                m("iter_04", 4, None, None)]
    # [-0.05, 0.15]: iter_00 + iter_03 leave (0, 0.05) open; iter_01 or iter_02 fills it
    assert engine.choose_composite(measured, -0.05, 0.15, 2) == ["iter_01", "iter_03"]
    assert engine.choose_composite(measured, -0.05, 0.15, 3) == ["iter_00", "iter_02",
                                                                   "iter_03"]
    assert engine.choose_composite([measured[-1]], -0.05, 0.15, 3) == []


def test_reproduce_rabbit_refuses_a_directory_of_another_run(quick_run):
    out, _ = quick_run
    proc = subprocess.run([sys.executable, "-m", "manifold_control.cli", "reproduce", "rabbit",
                           "--out", out, "--seed", "1", "--quiet"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert "different configuration" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_an_unknown_effort_form_is_refused_before_anything_is_written(tmp_path):
    out = str(tmp_path / "bad")
    with pytest.raises(ValueError, match="eq. 8 form"):
        rabbit.run(out, dataclasses.replace(rabbit.RabbitConfig.quick(), effort_form="cubic"),
                   progress=False)
    assert not os.path.exists(out)


def test_quick_run_reproduces_the_reference_summary(quick_run):
    """The engine's RABBIT spec gives the summary of the original pipeline."""
    from summaries import differences, reference, without_added

    _, summary = quick_run
    ref = reference("rabbit")
    assert differences(without_added(summary, ref), ref) == []


def test_the_mfpt_terrains_are_the_trials_kind():
    """RABBIT's MFPT phase (off in the quick run): i.i.d. slopes around its start incline
    and the stationary walk over the trials' range, in their steps and tile lengths."""
    cfg = rabbit.RabbitConfig()
    spec = rabbit.RabbitExperiment.__new__(rabbit.RabbitExperiment)
    spec.config = cfg
    models = spec.mfpt_terrains()
    assert set(models) == {"iid", "walk"}
    iid, walk = models["iid"], models["walk"]
    assert (iid.mean, iid.std) == (cfg.start_incline, cfg.mfpt_std)
    t = cfg.trials
    assert (walk.lo, walk.hi, walk.step, walk.length_range) == (
        t.low, t.high, t.step, (t.min_length, t.max_length))
    for m in models.values():
        m.validate()
    assert spec.mfpt_sigma_mean() == cfg.start_incline
    assert cfg.mfpt.rings == "chosen" and rabbit.RabbitConfig.quick().mfpt.stride_budget == 0


def test_validated_rings_are_the_greedy_choice_on_validation_terrains(quick_run, tmp_path):
    out, _ = quick_run
    again = str(tmp_path / "validated")
    shutil.copytree(os.path.join(out, "rings"), os.path.join(again, "rings"))
    cfg = rabbit.RabbitConfig.quick()
    cfg = dataclasses.replace(cfg, composite_choice="validated",
                              trials=dataclasses.replace(cfg.trials, validation=2))
    exp = rabbit.RabbitExperiment(again, cfg, progress=False)
    names = [f"iter_0{k}" for k in range(3)]
    rings = [(n, exp.load_ring(n)) for n in names]
    measured = [json.load(open(os.path.join(out, "measurements", f"{n}.json"))) for n in names]
    with exp:
        chosen, rule, tested = exp.choose(rings, [], [{}] + measured)
    assert "validation" in rule and 1 <= len(chosen) <= 2
    usable = [m["name"] for m in measured if m["margins"]["lower"] is not None]
    singles = {n: tested[n]["crossed"] for n in usable}
    assert set(singles) <= set(tested)  # every usable ring was tried alone
    # the first ring crosses the most validation terrains alone
    assert any(singles.get(n) == max(singles.values()) for n in chosen)
    if len(chosen) == 2:  # a second ring only where it crosses more
        pair = next(k for k in tested if set(k.split("+")) == set(chosen))
        assert tested[pair]["crossed"] > max(singles.values())
    # the counts are the composite's walks over the validation terrains, walked anew
    t = cfg.trials
    grounds = [t.terrain(t.validation_first_seed + i) for i in range(2)]
    key = next(k for k in tested if set(k.split("+")) == set(chosen))
    comp = files.compose([files.load_controller(os.path.join(again, "rings", f"{n}.npz"))
                          for n in key.split("+")])
    start = min((r for n, r in rings if n in chosen), key=lambda r: abs(r.incline))
    stats = walking.walk_many(exp.walker, manifold.action, comp.params, start.start_state,
                              grounds, dt=cfg.dt)
    assert stats["outcomes"].get("success", 0) == tested[key]["crossed"]
    assert os.path.exists(os.path.join(again, "measurements", "validation", f"{key}.json"))
    # a resumed run reads the cached walks back and chooses the same
    with exp:
        assert exp.choose(rings, [], [{}] + measured)[0] == chosen
