"""Sweeps over seeds: seed lists, statistics, aggregation, the out-directory checks, the
backends (a cheap task on spawned processes) and the command line's bad input.

The quick compass sweep itself (local against Ray against serial runs, and resuming)
is ``tests/test_sweep_runs.py``.
"""

import json
import os

import numpy as np
import pytest
from summaries import reference

from manifold_control import cli, machine
from manifold_control.errors import InputError
from manifold_control.experiments import backends, registry, sweep


def test_seed_lists():
    assert sweep.parse_seeds("0-3") == [0, 1, 2, 3]
    assert sweep.parse_seeds("7") == [7]
    assert sweep.parse_seeds("0-2, 9") == [0, 1, 2, 9]
    for bad in ("5-2", "a", "1,1", "-1", "0-", ""):
        with pytest.raises(InputError):
            sweep.parse_seeds(bad)


def test_statistics_of_known_values():
    s = sweep.statistics([5.0, 1.0, 3.0, 2.0, 4.0], np.random.default_rng(0), 2000)
    assert (s["n"], s["median"], s["iqr"], s["min"], s["max"], s["mean"]) == (
        5, 3.0, [2.0, 4.0], 1.0, 5.0, 3.0)
    for key in ("median_ci95", "mean_ci95"):
        lo, hi = s[key]
        assert 1.0 <= lo < 3.0 < hi <= 5.0
    again = sweep.statistics([5.0, 1.0, 3.0, 2.0, 4.0], np.random.default_rng(0), 2000)
    assert again == s  # seeded
    one = sweep.statistics([0.8], np.random.default_rng(0), 100)
    assert one["median_ci95"] == one["mean_ci95"] == [0.8, 0.8]


def test_bootstrap_interval_of_the_mean_covers_the_truth():
    """Percentile bootstrap of the mean of 30 normal draws: ~95% coverage (>= 88% of 200
    seeded repetitions; a wrong interval, e.g. of the median of one resample, fails)."""
    rng = np.random.default_rng(1)
    covered = 0
    for _ in range(200):
        lo, hi = sweep.statistics(rng.normal(2.0, 1.0, 30), rng, 1000)["mean_ci95"]
        covered += lo <= 2.0 <= hi
    assert covered >= 176


def test_figures_of_merit_of_the_reference_summaries():
    c = reference("compass")
    m = sweep.figures_of_merit(c)
    assert m["coverage_low"] == c["coverage"][0] and m["coverage_high"] == c["coverage"][1]
    assert m["composite_success"] == c["rough_terrain_stats"]["composite"]["success_rate"]
    assert m["composite_descent_success"] == (
        c["rough_terrain_descent_stats"]["composite"]["success_rate"])
    assert m["baseline_success"] == c["rough_terrain_stats"]["passive"]["success_rate"]
    rings = [v["success_rate"] for k, v in c["rough_terrain_stats"].items()
             if k not in ("composite", "passive")]
    assert m["best_ring_success"] == max(rings)
    assert m["shaped_rings"] == len(c["rings"]) - 1
    assert m["wall_s"] == c["wall_s"]["total"]
    assert "composite_mfpt" not in m
    r = reference("rabbit")
    m = sweep.figures_of_merit(r)
    assert m["baseline_success"] == r["rough_terrain_stats"]["hzd"]["success_rate"]
    assert m["shaped_rings"] == len(r["iterations"]) - 1
    assert "composite_descent_success" not in m
    assert sweep.figures_of_merit({"mfpt": {"composite": {"mfpt": 12.5}}}) == {
        "composite_mfpt": 12.5}
    assert list(m) == [k for k in sweep.MERITS if k in m]


def _fake_sweep(out, seeds, experiment="compass"):
    tasks = [sweep.SeedTask(experiment, s, True, (), str(out)) for s in seeds]
    for t in tasks:
        d = sweep.seed_dir(str(out), t.seed)
        os.makedirs(d)
        summary = {"coverage": [-0.1 - 0.01 * t.seed, 0.0],
                   "rough_terrain_stats": {"composite": {"success_rate": 0.1 * t.seed},
                                           "passive": {"success_rate": 0.0},
                                           "ring_a": {"success_rate": 0.5}},
                   "rings": [{}] * (t.seed + 2), "platform": machine.describe(),
                   "wall_s": {"total": 10.0 + t.seed}}
        with open(os.path.join(d, "summary.json"), "w") as fh:
            json.dump(summary, fh)
    return tasks


def test_aggregate_writes_per_seed_values_statistics_and_the_figure(tmp_path):
    tasks = _fake_sweep(tmp_path, [0, 1, 2, 3])
    data = sweep.aggregate(str(tmp_path), "compass", tasks, elapsed_s=1.0)
    on_disk = json.loads((tmp_path / "sweep.json").read_text())
    assert on_disk == json.loads(json.dumps(data))
    assert (tmp_path / "sweep.png").stat().st_size > 10_000
    assert data["seeds"] == [0, 1, 2, 3] and data["schema"] == sweep.SCHEMA
    assert [r["composite_success"] for r in data["per_seed"]] == [0.1 * s for s in range(4)]
    st = data["statistics"]["composite_success"]
    assert st["median"] == pytest.approx(0.15) and st["min"] == 0.0 and st["n"] == 4
    assert st["iqr"] == pytest.approx([0.075, 0.225])
    assert data["statistics"]["shaped_rings"]["max"] == 4.0
    assert data["platforms"] == [machine.describe()]
    html = (tmp_path / "report.html").read_text()
    assert 'id="figure-sweep"' in html and "composite_success" in html
    again = sweep.aggregate(str(tmp_path), "compass", tasks, elapsed_s=2.0)
    assert {**again, "wall_s": None} == {**data, "wall_s": None}  # seeded bootstrap


def _cli(argv, capsys):
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def _listing(path):
    return sorted(os.path.relpath(os.path.join(d, f), path)
                  for d, _, fs in os.walk(path) for f in fs)


@pytest.mark.parametrize("argv, message", [
    (["--seeds", "5-2"], "range ends below its start"),
    (["--seeds", "0-1", "--backend", "ray", "--address", "127.0.0.1:1"],
     "no Ray cluster answers there"),
    (["--seeds", "0-1", "--address", "127.0.0.1:1"], "--address applies to --backend ray"),
    (["--seeds", "0-1", "--backend", "ray", "--address", "nowhere"], "expected HOST:PORT"),
    (["--seeds", "0-1", "--u-max", "100"], "--u-max does not apply to reproduce compass"),
])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, argv, message):
    out = tmp_path / "sweep"
    rc, stdout, err = _cli(["sweep", "compass", "--quick", "--out", str(out), *argv], capsys)
    assert rc == 2 and message in err and err.count("\n") == 1 and stdout == ""
    assert not out.exists()


def test_an_out_of_another_kind_is_refused(tmp_path, capsys):
    """A run directory, another experiment's sweep, or seeds of another configuration or
    experiment: one line, exit 2, nothing written."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    other = tmp_path / "other"
    _fake_sweep(other, [0])
    (other / "sweep.json").write_text(json.dumps({"experiment": "rabbit"}))
    foreign = tmp_path / "foreign"
    (foreign / "seed_000").mkdir(parents=True)
    from manifold_control.experiments import config as config_mod

    (foreign / "seed_000" / "config.json").write_text(json.dumps(config_mod.to_dict(
        registry.build_config("rabbit", quick=True))))
    default = tmp_path / "default"
    (default / "seed_003").mkdir(parents=True)
    (default / "seed_003" / "config.json").write_text(json.dumps(config_mod.to_dict(
        registry.build_config("compass", seed=3))))
    for out, message in ((run, "holds a run of reproduce"),
                         (other, "holds a sweep of rabbit"),
                         (foreign, "seed_000 holds a run of another experiment"),
                         (default, "seed_003 holds a run with another configuration")):
        before = _listing(out)
        rc, _, err = _cli(["sweep", "compass", "--quick", "--seeds", "0-3", "--out",
                           str(out)], capsys)
        assert rc == 2 and message in err and err.count("\n") == 1, err
        assert _listing(out) == before


def _square(task):
    if task < 0:
        raise InputError(f"negative task {task}")
    with open(os.path.join(os.environ["SWEEP_TEST_DIR"], f"{task}.txt"), "w") as fh:
        fh.write(str(task * task))
    return task


def test_the_local_backend_spawns_workers_and_raises_a_tasks_error(tmp_path, monkeypatch):
    monkeypatch.setenv("SWEEP_TEST_DIR", str(tmp_path))
    with backends.open_backend("local", processes=2, tasks=3) as pool:
        assert pool.processes == 2 and pool.threads >= 1
        pool.run(_square, [1, 2, 3], progress=False, done=0, total=3)
        with pytest.raises(InputError, match="negative task -1"):
            pool.run(_square, [-1], progress=False, done=0, total=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["1.txt", "2.txt", "3.txt"]
    assert (tmp_path / "3.txt").read_text() == "9"


_ORPHAN_SCRIPT = '''
import os, sys, time
from manifold_control.experiments import backends

def sleeper(task):
    with open(os.path.join(sys.argv[1], f"{os.getpid()}.pid"), "w") as fh:
        fh.write("")
    time.sleep(120)

if __name__ == "__main__":
    with backends.open_backend("local", processes=2, tasks=2) as pool:
        pool.run(sleeper, [0, 1], progress=False, done=0, total=2)
'''


def test_a_killed_sweep_leaves_no_worker_behind(tmp_path):
    """SIGKILL the process running the local backend: its workers end too (they would
    otherwise hold their seeds' locks)."""
    import signal
    import subprocess
    import sys
    import time

    script = tmp_path / "sweep_script.py"
    script.write_text(_ORPHAN_SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path)])
    deadline = time.monotonic() + 120
    while len(list(tmp_path.glob("*.pid"))) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    pids = [int(p.stem) for p in tmp_path.glob("*.pid")]
    assert len(pids) == 2
    proc.send_signal(signal.SIGKILL)
    proc.wait()

    def alive(pid):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        with open(f"/proc/{pid}/stat") as fh:  # a zombie is not running
            return fh.read().split(")")[-1].split()[0] != "Z"

    deadline = time.monotonic() + 30
    while any(alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(alive(p) for p in pids)
