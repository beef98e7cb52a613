"""The command-line contract (DESIGN.md): command names, JSON keys, one-line errors.

Commands run in this process through ``cli.main`` (what the console script calls), with
its output captured; the end-to-end tests through a subprocess are the ``passive`` one
here, the bad-input ones below and those of ``test_reliability.py``."""

import contextlib
import io
import json
import subprocess
import sys
from types import SimpleNamespace

import pytest

from manifold_control import cli


def run(*args, check=True):
    """``manifold-control ARGS`` in this process: its exit code, stdout and stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(list(args))
    proc = SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def run_subprocess(*args):
    proc = subprocess.run([sys.executable, "-m", "manifold_control.cli", *args],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return proc


def run_json(*args):
    return json.loads(run(*args, "--json").stdout)


def test_passive_json_keys():
    d = json.loads(run_subprocess("passive", "--slope", "-0.0525", "--json").stdout)
    assert {"fixed_point", "period", "step_length", "speed", "multipliers", "stable"} <= set(d)
    assert abs(d["period"] - 0.73446) < 1e-5
    assert d["multipliers"] == sorted(d["multipliers"], reverse=True)
    assert d["stable"] is True


def test_simulate_json_keys():
    d = run_json("simulate", "--model", "compass", "--slope", "-0.0525", "--seconds", "3",
                 "--batch", "4")
    assert {"strides", "wall_s", "sim_s", "final_state"} <= set(d)
    assert d["strides"] == 4 * 4 and len(d["final_state"]) == 4
    assert 0 < d["sim_s"] <= d["wall_s"]


def test_terrain_and_walk_passive(tmp_path):
    out = tmp_path / "rough.json"
    run("terrain", "rough", "--seed", "3", "--out", str(out))
    assert json.loads(out.read_text())["tiles"]
    slope = tmp_path / "slope.json"
    slope.write_text(json.dumps({"tiles": [{"length": 6.0, "incline": -0.0525}], "runup": 0.0}))
    d = run_json("walk", "passive", "--terrain", str(slope))
    assert {"outcome", "success", "steps", "distance", "time"} <= set(d)
    assert d["success"] is True and d["steps"] >= 10 and d["distance"] > 6.0


@pytest.mark.parametrize("args, message", [
    (("passive", "--slope", "nan"), "must be finite"),
    (("simulate", "--model", "nosuch"), "unknown model"),
    (("walk", "passive", "--terrain", "missing.json"), "not found"),
    (("walk", "nosuch.npz", "--terrain", "BAD"), "not valid JSON"),
    (("passive", "--slope", "0.02"), "downhill"),
])
def test_bad_input_gives_one_line_and_exit_2(tmp_path, args, message):
    args = tuple(str(tmp_path / "bad.json") if a == "BAD" else a for a in args)
    (tmp_path / "bad.json").write_text("{oops")
    proc = subprocess.run([sys.executable, "-m", "manifold_control.cli", *args],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr


def test_parser_knows_every_contract_command():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert {"passive", "sweep-passive", "simulate", "walk", "terrain"} <= set(sub.choices)


@pytest.fixture(scope="module")
def ring_file(tmp_path_factory):
    from manifold_control import simulate
    from manifold_control.control import files
    from manifold_control.control import ring as ring_mod
    from manifold_control.walkers.compass_gait import CompassGait

    walker = CompassGait()
    ring = ring_mod.build_ring(walker, simulate.ZeroPolicy(1), None, walker.default_state(),
                               incline=-0.05, options=ring_mod.RingOptions(n_pe=20))
    path = tmp_path_factory.mktemp("ctl") / "ring.npz"
    files.save_controller(path, ring.params, walker="compass", kind="ring",
                          rings=[{"ring_id": 0, "incline": -0.05, "iteration": 0}],
                          info=ring.info())
    return path


def test_walk_and_margins_accept_controller_files(ring_file, tmp_path):
    slope = tmp_path / "slope.json"
    slope.write_text(json.dumps({"tiles": [{"length": 4.0, "incline": -0.05}], "runup": 0.0}))
    d = run_json("walk", str(ring_file), "--terrain", str(slope))
    assert d["success"] is True and d["steps"] >= 6
    m = run_json("margins", str(ring_file), "--model", "compass", "--step", "0.02")
    # the zero-policy ring is the passive walker: its 10 s range brackets -0.05
    assert m["lower"] < -0.06 < -0.04 < m["upper"] < -0.02


def test_broken_controller_file_is_refused(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    slope = tmp_path / "slope.json"
    slope.write_text(json.dumps({"tiles": [{"length": 1.0, "incline": -0.05}]}))
    proc = run("walk", str(bad), "--terrain", str(slope), check=False)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "bad.npz" in proc.stderr


def test_rabbit_gait_json_keys():
    d = run_json("rabbit-gait")
    assert {"speed", "step_length", "period", "cost", "multipliers", "peak_torque",
            "stable"} <= set(d)
    assert d["stable"] is True and d["multipliers"][0] < 1 and d["peak_torque"] <= 150
    assert abs(d["speed"] - 0.75) < 0.05


def test_gait_of_every_walker_with_a_design(tmp_path):
    """``gait --model M`` reports the shipped gait of each walker with a gait design; the
    figure and the GIF are written for one that is not RABBIT."""
    assert run_json("gait", "--model", "rabbit") == run_json("rabbit-gait")
    png, gif = tmp_path / "g.png", tmp_path / "g.gif"
    d = run_json("gait", "--model", "threelink", "--figure", str(png), "--gif", str(gif))
    assert d["stable"] is True and d["peak_torque"] <= 50 and abs(d["speed"] - 1.0) < 0.01
    assert png.stat().st_size > 1000 and gif.read_bytes()[:3] == b"GIF"


def test_walk_hzd_on_flat_ground(tmp_path):
    flat = tmp_path / "flat.json"
    flat.write_text(json.dumps({"tiles": [{"length": 2.0, "incline": 0.0}], "runup": 0.5}))
    d = run_json("walk", "hzd", "--terrain", str(flat))
    assert d["success"] is True and d["steps"] >= 4


def test_gradcheck_compass():
    # reverse mode only: tests/test_pathwise.py checks the forward sensitivities in-process
    d = run_json("gradcheck", "--model", "compass", "--directions", "6", "--no-forward")
    assert d["n_impacts"] >= 3 and d["rev_vs_fd_max"] < 1e-5 and d["passed"] is True
    assert d["fd_scheme"] == "richardson" and "fwd_vs_rev" not in d
