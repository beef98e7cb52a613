"""The quick compass sweep of seeds 0-1 on both backends: the same per-seed summaries as
each other and as the serial ``reproduce`` run of the same seed; a rerun skips finished
seeds, and an interrupted sweep, rerun, writes the same ``sweep.json``."""

import json
import os
import shutil

import pytest

from manifold_control import cli
from manifold_control.experiments import sweep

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
