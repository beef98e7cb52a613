"""Reliability: bad input never reaches a traceback; run directories are locked, checked
and timed over their parts; walks are bounded (docs/reliability.md)."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from manifold_control import cli, terrain, validation, walkers
from manifold_control.control import files
from manifold_control.control import manifold as mf
from manifold_control.experiments import rundir, walking


def call(*args: str) -> tuple[int, str, str]:
    """``cli.main`` in-process: (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(list(args))
    return code, out.getvalue(), err.getvalue()


def ring_file(path, walker: str = "compass", incline: float = -0.05) -> str:
    w = walkers.get(walker)
    n, m = w.n_state, w.n_control
    x0 = np.asarray(w.default_state())
    params = mf.make_params(x0 + 0.01 * np.arange(4 * n).reshape(4, n) / n,
                            np.zeros((4, n + 1, m)), np.ones(n), 1.0, np.zeros(4))
    files.save_controller(path, params, walker=walker, kind="ring",
                          rings=[{"ring_id": 0, "incline": incline, "iteration": 0}],
                          info={"incline": incline, "iteration": 0,
                                "start_state": [float(v) for v in x0]})
    return str(path)


@pytest.fixture(scope="module")
def input_folder(tmp_path_factory):
    """A folder of inputs where no command may write anything."""
    tmp_path = tmp_path_factory.mktemp("inputs")
    (tmp_path / "slope.json").write_text(json.dumps(
        {"tiles": [{"length": 6.0, "incline": -0.0525}], "runup": 0.0}))
    (tmp_path / "huge_tile.json").write_text(json.dumps(
        {"tiles": [{"length": 1e300, "incline": -0.05}]}))
    (tmp_path / "deep.json").write_text("[" * 100_000)
    (tmp_path / "big_int.json").write_text('{"tiles": [{"length": 1' + "0" * 400
                                           + ', "incline": 0}]}')
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir").mkdir()
    ring_file(tmp_path / "compass.npz")
    ring_file(tmp_path / "rabbit.npz", "rabbit", 0.0)
    return tmp_path


@pytest.fixture
def inputs(input_folder, monkeypatch):
    monkeypatch.chdir(input_folder)
    return input_folder


# every case: exit 2, one line naming the problem, nothing written (docs/reliability.md)
BAD = [
    (("walk", "passive", "--terrain", "adir"), "not a regular file"),
    (("walk", "passive", "--terrain", "missing.json"), "not found"),
    (("walk", "passive", "--terrain", "huge_tile.json"), "(at most 1000.0 m)"),
    (("walk", "passive", "--terrain", "deep.json"), "nested too deeply"),
    (("walk", "passive", "--terrain", "big_int.json"), "out of range"),
    (("walk", "passive", "--terrain", "slope.json", "--gif", "afile/x.gif"),
     "is not a directory"),
    (("walk", "passive", "--terrain", "slope.json", "--gif", "adir"), "is a directory"),
    (("walk", "passive", "--terrain", "slope.json", "--seconds", "1e300"), "(0, 600]"),
    (("walk", "hzd", "--terrain", "slope.json", "--model", "compass"),
     "threelink controller, not compass"),
    (("walk", "rabbit.npz", "--terrain", "slope.json", "--model", "compass"),
     "rabbit controller"),
    (("walk", "compass.npz", "--terrain", "slope.json", "--model", "rabbit"),
     "compass controller"),
    (("walk", "passive", "--terrain", "slope.json", "--model", "biped"), "unknown model"),
    (("margins", "hzd", "--model", "compass"), "threelink controller, not compass"),
    (("margins", "passive", "--min", "0.1", "--max", "-0.1"), "--min 0.1 is above --max"),
    (("margins", "passive", "--step", "1e-300"), "incline step"),
    (("margins", "passive", "--center", "0.25", "--max", "0.2"), "outside --min"),
    (("margins", "passive", "--min", "-0.6", "--max", "0.6", "--step", "0.0001"),
     "grid points"),
    (("simulate", "--seed", "-1"), "a seed must be"),
    (("simulate", "--seed", str(2**32)), "a seed must be"),
    (("simulate", "--seconds", "1e300"), "time bound"),
    (("simulate", "--seconds", "inf"), "must be finite"),
    (("simulate", "--dt", "1e-300"), "RK4 step"),
    (("simulate", "--dt", "100"), "RK4 step"),
    (("simulate", "--batch", str(10**12)), "batch size"),
    (("simulate", "--seconds", "3600", "--dt", "1e-4"), "RK4 steps (at most"),
    (("simulate", "--batch", "1000000", "--seconds", "3600", "--dt", "0.02"), "GiB"),
    (("simulate", "--slope", "1.5"), "[-0.6, 0.6]"),
    (("simulate", "--model", "nosuch"), "unknown model"),
    (("passive", "--slope", "nan"), "must be finite"),
    (("sweep-passive", "--lower", "-0.01", "--upper", "-0.2"), "--lower <= -0.0525"),
    (("sweep-passive", "--step", "1e-300"), "incline step"),
    (("sweep-passive", "--out", "afile/s.png"), "is not a directory"),
    (("terrain", "rough", "--seed", "-1", "--out", "t.json"), "a seed must be"),
    (("terrain", "rough", "--seed", "1", "--out", "adir"), "is a directory"),
    (("terrain", "rough", "--seed", "1", "--out", "afile/t.json"), "is not a directory"),
    (("terrain", "rough", "--seed", "1", "--min-length", "2", "--max-length", "1", "--out",
      "t.json"), "--min-length 2.0 is above --max-length 1.0"),
    (("terrain", "rough", "--seed", "1", "--max-length", "1e300", "--out", "t.json"),
     "tile length"),
    (("terrain", "rough", "--seed", "1", "--step", "1e-300", "--out", "t.json"),
     "incline step"),
    (("terrain", "rough", "--seed", "1", "--extreme", "5", "--out", "t.json"), "incline"),
    (("terrain", "rough", "--seed", "1", "--tiles", str(10**9), "--profile", "walk",
      "--out", "t.json"), "tile count"),
    (("reproduce", "compass", "--quick", "--seed", "-1", "--out", "r"), "a seed must be"),
    (("reproduce", "compass", "--quick", "--out", "afile"), "not a directory"),
    (("reproduce", "compass", "--quick", "--out", "afile/r"), "is not a directory"),
    (("reproduce", "compass", "--quick", "--batch", str(10**12), "--out", "r"), "search batch"),
    (("reproduce", "compass", "--quick", "--workers", str(10**6), "--out", "r"), "worker"),
    (("reproduce", "rabbit", "--quick", "--u-max", "1e300", "--out", "r"), "u_max"),
    (("rabbit-gait", "--design", "afile/g.json"), "is not a directory"),
    (("rabbit-gait", "--figure", "afile/g.png"), "is not a directory"),
    (("rabbit-gait", "--seed", "-1"), "a seed must be"),
    (("gradcheck", "--seed", "-1"), "a seed must be"),
    (("gradcheck", "--directions", str(10**9)), "direction count"),
]


@pytest.mark.parametrize("args, message", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_is_one_line_exit_2_nothing_written(inputs, args, message):
    before = sorted(os.listdir(inputs))
    code, out, err = call(*args)
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and message in lines[0], err
    assert "Traceback" not in err and out == ""
    assert sorted(os.listdir(inputs)) == before


def test_output_paths_are_checked_before_any_work(inputs, monkeypatch):
    def no_work(*args, **kwargs):
        raise AssertionError("the walk ran before the output path was checked")

    monkeypatch.setattr(walking, "walk", no_work)
    code, _, err = call("walk", "passive", "--terrain", "slope.json", "--gif", "afile/w.gif")
    assert code == 2 and "--gif" in err


def test_an_unexpected_error_is_one_line_exit_1_and_debug_shows_it(inputs, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("something inside broke\nsecond line")

    monkeypatch.setattr(walking, "walk_named", broken)
    code, _, err = call("walk", "passive", "--terrain", "slope.json")
    assert code == 1
    assert err.strip().splitlines() == [
        "manifold-control: internal error: RuntimeError: something inside broke; rerun "
        "with --debug for the traceback"]
    code, _, err = call("walk", "passive", "--terrain", "slope.json", "--debug")
    assert code == 1 and "Traceback" in err and "something inside broke" in err


def test_the_incline_limit_of_terrain_files_is_the_limit_of_every_option():
    parse = cli.build_parser().parse_args
    for args in (["simulate", "--slope"], ["passive", "--slope"], ["margins", "p", "--min"],
                 ["terrain", "rough", "--seed", "0", "--out", "t", "--extreme"]):
        assert parse(args + [str(terrain.MAX_INCLINE)]) is not None
        with pytest.raises(SystemExit):
            with contextlib.redirect_stderr(io.StringIO()):
                parse(args + [str(terrain.MAX_INCLINE + 1e-9)])


def test_an_option_given_its_default_value_is_accepted():
    """Passing an option its documented default (``--validation-walks 0``: off) parses to
    the same namespace as leaving it out."""
    parse = cli.build_parser().parse_args
    for command in (["reproduce", "compass"], ["sweep", "compass", "--seeds", "0-1"]):
        assert parse(command + ["--validation-walks", "0"]) == parse(command)


def test_terrain_files_are_bounded():
    with pytest.raises(terrain.TerrainError, match="tiles"):
        terrain.TileTerrain((terrain.Tile(0.5, 0.0),) * (terrain.MAX_TILES + 1)).validate()
    with pytest.raises(terrain.TerrainError, match="runup"):
        terrain.TileTerrain((terrain.Tile(0.5, 0.0),), runup=1e9).validate()
    terrain.TileTerrain((terrain.Tile(terrain.MAX_TILE_LENGTH, 0.0),)).validate()


def test_the_walk_time_bound_scales_with_length_up_to_a_cap():
    short = terrain.TileTerrain((terrain.Tile(3.0, 0.0),), runup=0.0)
    assert walking.default_seconds(short) == pytest.approx(3.0 / walking.SLOWEST_SPEED + 5)
    long = terrain.TileTerrain((terrain.Tile(0.8, -0.05),) * terrain.MAX_TILES)
    assert walking.default_seconds(long) == walking.MAX_SECONDS
    assert validation.check_steps(walking.MAX_SECONDS, 2e-3) <= validation.MAX_STEPS


def test_a_walk_in_pieces_is_the_same_walk(compass, monkeypatch):
    ground = terrain.TileTerrain((terrain.Tile(6.0, -0.0525),), runup=0.0)
    x0 = compass.default_state()
    whole = walking.walk(compass, walking.simulate.ZeroPolicy(1), None, x0, ground, seconds=3.0,
                         dt=1e-2, record=False)
    monkeypatch.setattr(walking, "PIECE_SECONDS", 1.0)
    pieces = walking.walk(compass, walking.simulate.ZeroPolicy(1), None, x0, ground,
                          seconds=3.0, dt=1e-2, progress=True)
    a, b = whole.summary(), pieces.summary()
    assert a["steps"] == b["steps"] >= 3 and a["outcome"] == b["outcome"]
    assert b["time"] == pytest.approx(a["time"], abs=1e-9)
    assert b["distance"] == pytest.approx(a["distance"], abs=1e-9)
    np.testing.assert_allclose(np.asarray(pieces.rollout.x), np.asarray(whole.rollout.x),
                               atol=1e-9)
    n = int(whole.rollout.n_impacts)
    np.testing.assert_allclose(np.asarray(pieces.rollout.impacts.time[:n]),
                               np.asarray(whole.rollout.impacts.time[:n]), atol=1e-9)
    assert np.all(np.diff(np.asarray(pieces.rollout.dense.t)) >= 0)


# --- run directories ----------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class TinyConfig:
    seed: int = 0


def open_run(out, **kwargs) -> rundir.RunDir:
    return rundir.RunDir(str(out), TinyConfig(**kwargs), "compass", progress=False)


def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_a_second_run_on_the_same_directory_is_refused(tmp_path):
    first = open_run(tmp_path / "run")
    lock = json.loads((tmp_path / "run" / rundir.LOCK).read_text())
    assert lock["pid"] == os.getpid() and lock["host"] == socket.gethostname()
    with pytest.raises(rundir.RunDirBusy, match="in use by another run"):
        open_run(tmp_path / "run")
    first.close()
    assert not (tmp_path / "run" / rundir.LOCK).exists()
    with open_run(tmp_path / "run"):
        assert (tmp_path / "run" / rundir.LOCK).exists()
    assert not (tmp_path / "run" / rundir.LOCK).exists()
    dropped = open_run(tmp_path / "run")
    del dropped  # released when the object goes
    assert not (tmp_path / "run" / rundir.LOCK).exists()


def test_a_stale_lock_is_taken_over_with_a_warning(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / rundir.LOCK).write_text(json.dumps(
        {"pid": dead_pid(), "host": socket.gethostname(), "started": "then"}))
    with open_run(out):
        assert json.loads((out / rundir.LOCK).read_text())["pid"] == os.getpid()
    assert "took over the stale lock" in (out / "log.txt").read_text()
    assert "took over the stale lock" in capsys.readouterr().err


@pytest.mark.parametrize("content, message", [
    (json.dumps({"pid": 1, "host": "elsewhere", "started": "now"}), "on elsewhere"),
    ("\x00garbage", "unreadable"),
])
def test_a_lock_of_another_host_or_unreadable_is_respected(tmp_path, content, message):
    out = tmp_path / "run"
    out.mkdir()
    (out / rundir.LOCK).write_text(content)
    with pytest.raises(rundir.RunDirBusy, match=message):
        open_run(out)
    assert sorted(os.listdir(out)) == [rundir.LOCK]


def test_temporary_files_of_an_interrupted_run_are_removed(tmp_path):
    out = tmp_path / "run"
    (out / "rings").mkdir(parents=True)
    (out / "rings" / ".ring_start.npz.abc123.tmp").write_bytes(b"half")
    (out / ".tmp-trials.json").write_text("{")
    with open_run(out):
        pass
    assert not (out / "rings" / ".ring_start.npz.abc123.tmp").exists()
    assert not (out / ".tmp-trials.json").exists()
    assert "removed 2 temporary file(s)" in (out / "log.txt").read_text()


def valid_pieces(out) -> dict[str, bytes]:
    """One valid piece of every kind a run reads back, written into ``out``."""
    with open_run(out) as run:
        run.wall_s()
    ring_file(out / "rings" / "ring_start.npz")
    pieces = {
        "measurements/ring_start.json": {"name": "ring_start", "incline": -0.05,
                                         "margins": {"lower": -0.1, "upper": 0.0}},
        "measurements/partners/iter_01.json": {"success_rate": 1.0, "outcomes": {}, "n": 1,
                                               "crossed": [True]},
        "measurements/validation/all-ring_start.json": {
            "success_rate": 0.5, "outcomes": {}, "n": 2, "crossed": [True, False]},
        # a walk stopped once it could not beat its parent (walk_until_failures)
        "measurements/validation/all-ring_down_01.json": {
            "n": 90, "walked": 24, "complete": False, "outcomes": {"fall": 3},
            "failed": [0, 4, 7], "crossed": None},
        "measurements/mfpt/iid_ring_start.json": {
            "mfpt": 9.1, "ci_low": 8.0, "ci_high": 10.5, "falls": 221, "steps": 2016,
            "walks": 253, "outcomes": {"fall": 221, "budget": 32}, "settled": True},
        # a held-out draw of ``mfpt-held-out``, kept beside the run's own pieces
        "measurements/mfpt_held_out/walk_composite_seed1_strides2000.json": {
            "method": "montecarlo", "mfpt": 168.0, "ci_low": 96.0, "ci_high": 325.0,
            "falls": 12, "steps": 2016, "walks": 44, "outcomes": {"fall": 12, "budget": 32},
            "settled": True},
        "trials.json": {"showcase": {"outcome": "success"}, "stats": {}},
        "rings/down_stopped.json": {"stopped": None},
    }
    for relpath, data in pieces.items():
        terrain.write_json_atomic(out / relpath, data)
    terrain.save(out / "rough_terrain.json", terrain.rough(0))
    kinds = ["config.json", "timings.json", "rings/ring_start.npz", "rough_terrain.json",
             *pieces]
    return {k: (out / k).read_bytes() for k in kinds}


def test_every_valid_piece_is_accepted(tmp_path):
    valid_pieces(tmp_path / "run")
    with open_run(tmp_path / "run"):
        pass


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty object"])
def test_a_damaged_piece_is_reported_in_one_line_naming_it(tmp_path, damage):
    out = tmp_path / "run"
    for relpath, good in valid_pieces(out).items():
        bad = {"truncated": good[: len(good) // 2],
               "garbage": bytes(range(256)) * 3,
               "empty object": b"{}"}[damage]
        if damage == "empty object" and (relpath.endswith(".npz") or relpath == "config.json"):
            continue  # an empty config.json is another configuration (refused too)
        (out / relpath).write_bytes(bad)
        with pytest.raises(rundir.DamagedPiece) as err:
            open_run(out)
        message = str(err.value)
        assert message.startswith(str(out / relpath) + " is damaged (") and "\n" not in message
        assert "delete" in message
        assert not (out / rundir.LOCK).exists()
        (out / relpath).write_bytes(good)
    with open_run(out):
        pass


def test_wall_times_add_up_over_the_parts_of_a_run(tmp_path):
    for part in range(2):
        with open_run(tmp_path / "run") as run:
            with run.timed("shaping"):
                pass
            wall = run.wall_s(total=10.0 + part)
    assert len(wall["parts"]) == 2
    assert wall["total"] == pytest.approx(21.0)
    assert wall["shaping"] == pytest.approx(sum(p["shaping"] for p in wall["parts"]))
    stored = json.loads((tmp_path / "run" / rundir.TIMINGS).read_text())
    assert stored["parts"] == wall["parts"]


# --- interrupts (real processes: SIGINT as a terminal's Ctrl-C sends it) ------------------
def start(args: list[str], stderr_path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [os.path.dirname(os.path.dirname(cli.__file__)), os.environ.get("PYTHONPATH", "")]))
    # SIGINT as in a terminal's foreground job (a test run in the background inherits it
    # ignored, and Python keeps it so)
    return subprocess.Popen([sys.executable, "-m", "manifold_control.cli", *args], env=env,
                            stdout=subprocess.PIPE, stderr=open(stderr_path, "w"), text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def wait_for(proc: subprocess.Popen, ready, what: str, timeout: float = 300.0) -> None:
    deadline = time.monotonic() + timeout
    while not ready():
        assert proc.poll() is None, f"the command ended before {what}"
        assert time.monotonic() < deadline, f"no {what} within {timeout} s"
        time.sleep(0.1)


def interrupt(proc: subprocess.Popen, stderr_path) -> list[str]:
    """SIGINT; the process must end (a generous bound against a hang, not a speed test:
    the measured times are in docs/reliability.md) with exit code 130 and one line."""
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=30)
    assert proc.returncode == 130
    lines = [line for line in open(stderr_path).read().split("\n") if line.strip()]
    assert lines[-1] == "manifold-control: interrupted" and "Traceback" not in "".join(lines)
    return lines


def test_ctrl_c_stops_a_run_and_a_second_run_is_refused_meanwhile(tmp_path):
    out = tmp_path / "run"
    proc = start(["reproduce", "compass", "--quick", "--out", str(out), "--quiet"],
                 tmp_path / "err1")
    wait_for(proc, lambda: (out / "log.txt").exists(), "run directory")
    code, _, err = call("reproduce", "compass", "--quick", "--out", str(out), "--quiet")
    assert code == 2 and "in use by another run" in err and len(err.strip().splitlines()) == 1
    time.sleep(1.0)  # well inside the initial ring's computation
    interrupt(proc, tmp_path / "err1")
    assert not (out / rundir.LOCK).exists()
    parts = json.loads((out / rundir.TIMINGS).read_text())["parts"]
    assert len(parts) == 1 and parts[0]["initial_ring"] > 0
    # a run killed outright leaves its lock: the next run takes it over
    proc = start(["reproduce", "compass", "--quick", "--out", str(out), "--quiet"],
                 tmp_path / "err2")
    wait_for(proc, lambda: (out / rundir.LOCK).exists(), "lock")
    proc.kill()
    proc.wait()
    assert (out / rundir.LOCK).exists()
    from manifold_control.experiments import compass

    with rundir.RunDir(str(out), compass.CompassConfig.quick(), "compass", progress=False):
        pass
    assert "took over the stale lock of pid" in (out / "log.txt").read_text()
    assert not [f for _, _, names in os.walk(out) for f in names if f.startswith(".tmp")]


def test_ctrl_c_stops_a_long_walk(tmp_path):
    ground = tmp_path / "long.json"
    ground.write_text(json.dumps({"tiles": [{"length": 0.8, "incline": -0.05}] * 2000}))
    proc = start(["walk", "passive", "--terrain", str(ground)], tmp_path / "err")
    # the progress bar of its pieces appears when the first piece starts compiling
    wait_for(proc, lambda: "walk passive" in (tmp_path / "err").read_text(), "progress bar")
    time.sleep(0.5)
    interrupt(proc, tmp_path / "err")


@pytest.mark.skipif(not os.path.exists("/proc/self/maps"), reason="needs /proc")
def test_ctrl_c_while_the_command_starts(tmp_path):
    proc = start(["simulate", "--seconds", "3000"], tmp_path / "err")
    # SIGINT while JAX is being imported: once its library is mapped into the process
    wait_for(proc, lambda: "jaxlib" in open(f"/proc/{proc.pid}/maps").read(), "JAX import")
    interrupt(proc, tmp_path / "err")


def test_a_run_made_before_settings_added_at_their_defaults_resumes(tmp_path):
    """A stored configuration lacking settings added later (ADDED_AT_DEFAULT: the
    validation walks) is the same run while today's values are their defaults; with
    another value it is a different run."""
    from manifold_control.experiments import compass
    from manifold_control.experiments import config as config_mod

    config = compass.CompassConfig.quick()
    full = config_mod.to_dict(config)
    old = {**full, "trials": {k: v for k, v in full["trials"].items()
                              if k not in ("validation_walks", "walk_tiles")}}
    out = tmp_path / "run"
    out.mkdir()
    terrain.write_json_atomic(out / "config.json", old)
    with rundir.RunDir(str(out), config, "compass", progress=False):
        pass
    walks = dataclasses.replace(config, trials=dataclasses.replace(config.trials,
                                                                   validation_walks=5))
    with pytest.raises(rundir.InputError, match="different configuration"):
        rundir.RunDir(str(out), walks, "compass", progress=False)


def test_a_run_made_before_later_settings_resumes_with_them(tmp_path):
    """A stored configuration lacking only the settings its class names as later ones
    (the MFPT phase's) resumes, and gains them; any other difference is still refused."""
    from manifold_control.experiments import compass
    from manifold_control.experiments import config as config_mod

    config = compass.CompassConfig.quick()
    full = config_mod.to_dict(config)
    old = {k: v for k, v in full.items() if k not in compass.CompassConfig.LATER_SETTINGS}
    out = tmp_path / "run"
    out.mkdir()
    terrain.write_json_atomic(out / "config.json", old)
    with rundir.RunDir(str(out), config, "compass", progress=False):
        pass
    assert json.loads((out / "config.json").read_text()) == full
    assert "gained the settings mfpt, mfpt_std" in (out / "log.txt").read_text()
    other = tmp_path / "other"
    other.mkdir()
    terrain.write_json_atomic(other / "config.json", {**old, "seed": 7})
    with pytest.raises(rundir.InputError, match="different configuration"):
        rundir.RunDir(str(other), config, "compass", progress=False)
