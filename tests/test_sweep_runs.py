"""The quick compass sweep of seeds 0-1 on both backends: the same per-seed summaries as
each other and as the serial ``reproduce`` run of the same seed; a rerun skips finished
seeds, and an interrupted sweep, rerun, writes the same ``sweep.json``."""

import json
import os
import shutil

import pytest

from manifold_control import cli
from manifold_control.experiments import registry, rundir, sweep

#: what may differ between two runs of the same seed: timings
TIMINGS = ("wall_s",)


def _summary(out, seed):
    with open(os.path.join(sweep.seed_dir(str(out), seed), "summary.json")) as fh:
        data = json.load(fh)
    return {k: v for k, v in data.items() if k not in TIMINGS}


def _results(data):
    """``sweep.json`` without its timings (the wall time, and the per-seed wall time)."""
    data = {k: v for k, v in data.items() if k != "wall_s"}
    data["per_seed"] = [{k: v for k, v in r.items() if k != "wall_s"} for r in data["per_seed"]]
    data["statistics"] = {k: v for k, v in data["statistics"].items() if k != "wall_s"}
    return data


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "local"
    data = sweep.run("compass", [0, 1], str(out), quick=True, backend="local",
                     progress=False)
    return out, data


def test_the_local_sweep_matches_the_serial_run(local_sweep, quick_compass_run):
    out, data = local_sweep
    serial_out, serial = quick_compass_run
    assert _summary(out, 0) == {k: v for k, v in serial.items() if k not in TIMINGS}
    assert _summary(out, 1) != _summary(out, 0)  # another seed, another run
    assert data["seeds"] == [0, 1] and [r["seed"] for r in data["per_seed"]] == [0, 1]
    for name in ("composite_success", "coverage_low", "coverage_high", "shaped_rings"):
        st = data["statistics"][name]
        assert st["n"] == 2 and st["min"] <= st["median"] <= st["max"]
    assert (out / "sweep.png").exists()


def test_the_ray_backend_gives_the_same_summaries(local_sweep, tmp_path, capsys):
    pytest.importorskip("ray")
    out, data = local_sweep
    ray_out = tmp_path / "ray"
    rc = cli.main(["sweep", "compass", "--quick", "--seeds", "0-1", "--backend", "ray",
                   "--out", str(ray_out), "--json", "--quiet"])
    stdout, err = capsys.readouterr()
    assert rc == 0, err
    printed = json.loads(stdout)
    for seed in (0, 1):
        assert _summary(ray_out, seed) == _summary(out, seed)
    assert _results({k: v for k, v in printed.items() if k != "out"}) == _results(data)
    import ray

    assert not ray.is_initialized()  # the command shut its Ray instance down


def test_a_rerun_skips_finished_seeds_and_an_interrupted_sweep_finishes_the_same(
        local_sweep, tmp_path):
    out, data = local_sweep
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    finished = os.path.join(sweep.seed_dir(str(copy), 0), "summary.json")
    stamp = os.stat(finished).st_mtime_ns
    again = sweep.run("compass", [0, 1], str(copy), quick=True, progress=False)
    assert _results(again) == _results(data) and os.stat(finished).st_mtime_ns == stamp
    # as a sweep killed during seed 1's trials leaves it: no summary, no trials, no sweep
    for name in ("summary.json", "trials.json"):
        os.remove(os.path.join(sweep.seed_dir(str(copy), 1), name))
    os.remove(copy / "sweep.json")
    resumed = sweep.run("compass", [0, 1], str(copy), quick=True, progress=False)
    assert os.stat(finished).st_mtime_ns == stamp
    assert _summary(copy, 1) == _summary(out, 1)
    assert _results(resumed) == _results(data)


def test_held_out_mfpt_of_a_sweep(local_sweep, tmp_path, capsys):
    """The held-out check walks the phase's best ring and the composite with the phase's
    estimator: on the phase's own seed it gives the phase's rows; on other draws, each
    seed's pooled estimates, their ratio and the statistics over seeds, cached."""
    from manifold_control.analysis import markov
    from manifold_control.experiments import held_out

    out, _ = local_sweep
    run = sweep.seed_dir(str(out), 0)
    summary = json.load(open(os.path.join(run, "summary.json")))
    cfg = summary["mfpt"]["config"]
    table = summary["mfpt"]["terrains"]["walk"]
    drop = ("wall_s", "total_s")
    for name in (table["best_single"], "composite"):
        again = held_out.remeasure(run, "walk", name, seed=cfg["seed"])
        assert ({k: v for k, v in again.items() if k not in drop}
                == {k: v for k, v in table["rows"][name].items() if k not in drop})
    argv = ["mfpt-held-out", str(out), "--seeds", "1-2", "--json", "--quiet"]
    assert cli.main(argv) == 0
    data = json.loads(capsys.readouterr().out)
    assert [s["seed"] for s in data["seeds"]] == [0, 1]
    assert data["settings"] == {"seeds": [1, 2], "stride_budget": cfg["stride_budget"]}
    for seed in (0, 1):
        folder = sweep.seed_dir(str(out), seed)
        per_run = json.load(open(os.path.join(folder, held_out.HELD_OUT_JSON)))
        phase = json.load(open(os.path.join(folder, "summary.json")))["mfpt"]["terrains"]
        for label, t in per_run["terrains"].items():
            assert t["best_single"] == phase[label]["best_single"]
            rows = t["rows"]
            for row in rows.values():  # the two draws, pooled
                assert len(row["per_seed"]) == 2
                assert row["falls"] == sum(r["falls"] for r in row["per_seed"])
                assert row["steps"] == sum(r["steps"] for r in row["per_seed"])
                assert all(cfg["stride_budget"] <= r["steps"]
                           < cfg["stride_budget"] + cfg["walks_at_once"]
                           for r in row["per_seed"])
                est = markov.mfpt_interval(row["falls"], row["steps"])[0]
                assert row["mfpt"] == (None if est == float("inf") else est)
            comp, best = rows["composite"], rows[t["best_single"]]
            if comp["mfpt"] is not None and best["mfpt"]:
                assert t["ratio"] == pytest.approx(comp["mfpt"] / best["mfpt"])
            assert data["seeds"][seed][label]["ratio"] == t["ratio"]
    st = data["statistics"]["walk"]["ratio"]
    assert st["n"] + st["undefined"] == 2
    for page in (os.path.join(run, "report.html"), os.path.join(str(out), "report.html")):
        assert 'id="mfpt-held-out"' in open(page).read()
    # the run directory opens again with the held-out draws among its pieces (a copy: the
    # sweep is shared)
    copy = tmp_path / "seed0"
    shutil.copytree(run, copy)
    with rundir.RunDir(str(copy), registry.build_config("compass", quick=True), "compass",
                       progress=False):
        pass
    # and a damaged draw is reported in one line that names it
    piece = sorted((copy / "measurements" / "mfpt_held_out").iterdir())[0]
    piece.write_text("{}")
    assert cli.main(["mfpt-held-out", str(copy), "--seeds", "1-2", "--quiet"]) == 2
    assert capsys.readouterr().err.strip() == (
        f"manifold-control: error: {piece} is damaged (lacks 'mfpt'); delete it and rerun "
        "to recompute it")
    # a rerun reads the cached estimates and writes the same figures
    assert cli.main(argv) == 0
    assert json.loads(capsys.readouterr().out) == data


@pytest.mark.parametrize("args, words", [
    (["--seeds", "0-2"], "other than the MFPT phase's 0"),
    (["--seeds", "x"], "--seeds 'x'"),
])
def test_held_out_mfpt_refuses_bad_input(local_sweep, capsys, args, words):
    out, _ = local_sweep
    assert cli.main(["mfpt-held-out", str(out), *args, "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1


def test_held_out_mfpt_needs_a_finished_run(tmp_path, capsys):
    assert cli.main(["mfpt-held-out", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "neither a run" in err and len(err.splitlines()) == 1
