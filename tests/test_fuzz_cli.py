"""Fuzz the CLI (Hypothesis): options at the edges of their domains, random terrain JSON,
damaged controller files. Never a traceback; exit 0 or 2, and one stderr line on failure.

Only the validation is exercised: the library calls that do the work (simulations, margin
searches, whole experiments) are replaced by a stub that stops the command with a bad-input
error, so an input that passes every check ends in one line too, within milliseconds.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import zipfile
from datetime import timedelta

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from manifold_control import cli, simulate, walkers
from manifold_control.analysis import limit_cycle, margins
from manifold_control.control import files, gait_design
from manifold_control.control import manifold as mf
from manifold_control.errors import InputError
from manifold_control.experiments import (
    backends,
    checks,
    compass,
    rabbit,
    threelink,
    walking,
)
from manifold_control.viz import gait as gait_viz

FUZZ = settings(max_examples=60, deadline=timedelta(seconds=5), derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])


PROGRESS = re.compile(r"\d+/\d+ \[")


class ReachedTheWork(InputError):
    """Raised by the stubs: the input passed every check."""


def _stub(*args, **kwargs):
    raise ReachedTheWork("reached the work")


WORK = [(simulate, "rollout"), (simulate, "rollout_batch"), (simulate, "compiled_rollout"),
        (walking, "walk"), (margins, "margins"), (limit_cycle, "continue_to"),
        (limit_cycle, "sweep"), (compass, "run"), (rabbit, "run"),
        (gait_design, "design_gait"), (gait_design, "gait_report"),
        (gait_viz, "gait_figure"), (gait_viz, "gait_gif"), (checks, "gradcheck"),
        (threelink, "run"), (backends, "open_backend")]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """Input files, and the work stubbed out, for the whole module."""
    path = tmp_path_factory.mktemp("fuzz")
    w = walkers.get("compass")
    x0 = np.asarray(w.default_state())
    files.save_controller(path / "ring.npz",
                          mf.make_params(x0 + 0.01 * np.eye(4), np.zeros((4, 5, 1)), np.ones(4),
                                         1.0, np.zeros(4)),
                          walker="compass", kind="ring",
                          rings=[{"ring_id": 0, "incline": -0.05, "iteration": 0}],
                          info={"incline": -0.05, "start_state": [float(v) for v in x0]})
    (path / "slope.json").write_text(json.dumps({"tiles": [{"length": 2.0, "incline": -0.05}]}))
    (path / "afile").write_text("x")
    (path / "adir").mkdir()
    patch = pytest.MonkeyPatch()
    for module, name in WORK:
        patch.setattr(module, name, _stub)
    patch.chdir(path)
    yield path
    patch.undo()


def check(*args: str) -> None:
    """The property: exit 0 (stdout then holds the answer) or 2 with one stderr line."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(list(args))
    text = err.getvalue()
    assert "Traceback" not in text, (args, text)
    assert code in (0, 2), (args, code, text)
    if code == 2:
        assert len(messages(text)) == 1, (args, text)


def messages(stderr: str) -> list[str]:
    """The lines of stderr, without progress-bar frames (a bar may run when the stub
    stops a command)."""
    return [line for line in (part.rsplit("\r", 1)[-1] for part in stderr.split("\n"))
            if line.strip() and not PROGRESS.search(line)]


EDGES = ["0", "-0", "-1", "1", "2", "1e-300", "-1e-300", "1e300", "-1e300", "nan", "inf",
         "-inf", str(2**32), str(2**32 - 1), str(2**63), str(10**400), "0.6", "-0.6",
         "0.6000001", "1e-5", "0.02", "3600", "3600.1", "0x10", "", " ", "abc", "1,5", "--"]
values = st.one_of(st.sampled_from(EDGES), st.integers(-2**70, 2**70).map(str),
                   st.floats(allow_nan=True, allow_infinity=True).map(repr),
                   st.text(max_size=6))
CONTROLLERS = ["passive", "hzd", "ring.npz", "missing.npz", "slope.json", "adir"]
PATHS = ["afile/x.png", "adir", "out/x.json", "", "new/sub/x.json", "afile"]
COMMANDS = {
    ("passive",): ["--slope"],
    ("sweep-passive",): ["--lower", "--upper", "--step", "--out"],
    ("simulate",): ["--model", "--slope", "--seconds", "--batch", "--dt", "--seed"],
    ("walk", "CONTROLLER", "--terrain", "slope.json"): ["--seconds", "--model", "--gif",
                                                        "--terrain"],
    ("margins", "CONTROLLER"): ["--model", "--center", "--step", "--min", "--max"],
    ("reproduce", "compass", "--quick"): ["--out", "--seed", "--batch", "--workers"],
    ("reproduce", "rabbit", "--quick"): ["--eta-fraction", "--u-max", "--effort-form",
                                         "--protocol"],
    ("sweep", "compass", "--quick", "--seeds", "0-1"): ["--seeds", "--out", "--processes",
                                                        "--workers", "--bootstrap-seed",
                                                        "--batch"],
    ("rabbit-gait",): ["--design", "--seed", "--maxiter", "--figure", "--gif"],
    ("gait",): ["--model", "--design", "--seed", "--maxiter", "--figure", "--gif"],
    ("gradcheck",): ["--model", "--directions", "--fd-scheme", "--seed"],
    ("terrain", "rough", "--out", "out/t.json"): ["--seed", "--out", "--start", "--extreme",
                                                  "--step", "--profile", "--tiles",
                                                  "--min-length", "--max-length"],
}


@st.composite
def command_lines(draw) -> list[str]:
    prefix, options = draw(st.sampled_from(sorted(COMMANDS.items())))
    args = [draw(st.sampled_from(CONTROLLERS)) if a == "CONTROLLER" else a for a in prefix]
    for option in draw(st.lists(st.sampled_from(options), max_size=4, unique=True)):
        paths = option in ("--out", "--gif", "--figure", "--design", "--terrain")
        args += [option, draw(st.sampled_from(PATHS) if paths else values)]
    if "terrain" in prefix and "--seed" not in args:
        args += ["--seed", draw(values)]
    return args


@FUZZ
@given(command_lines())
def test_fuzz_options(folder, args):
    check(*args)


json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-2**80, 2**80),
              st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=5)),
    lambda inner: st.one_of(st.lists(inner, max_size=4),
                            st.dictionaries(st.sampled_from(["tiles", "length", "incline",
                                                             "runup", "info", "x"]), inner,
                                            max_size=4)),
    max_leaves=12)
numbers = st.one_of(st.sampled_from([0, -0.0, 1e-300, 1e300, 0.6, -0.6, 0.61, 1000.0, 1000.1,
                                     10**400, float("nan"), float("inf")]),
                    st.floats(allow_nan=True, allow_infinity=True), st.integers(),
                    st.text(max_size=3))
terrains = st.one_of(
    json_values,
    st.fixed_dictionaries({"tiles": st.lists(st.fixed_dictionaries(
        {"length": numbers, "incline": numbers}), max_size=3)},
        optional={"runup": numbers, "info": json_values}))


@FUZZ
@given(terrains, st.integers(0, 400), st.booleans())
def test_fuzz_terrain_files(folder, data, cut, truncate):
    text = json.dumps(data)  # NaN and Infinity included, as Python writes them
    if truncate:
        text = text[:cut]
    (folder / "fuzz_terrain.json").write_text(text)
    check("walk", "passive", "--terrain", "fuzz_terrain.json")


def _npz(arrays: dict, meta: bytes) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays, metadata=np.frombuffer(meta, dtype=np.uint8))
    return buffer.getvalue()


@FUZZ
@given(st.sampled_from(["truncate", "flip", "metadata", "arrays"]), st.integers(0, 10**6),
       json_values, st.integers(0, 255))
def test_fuzz_controller_files(folder, how, where, meta, byte):
    good = (folder / "ring.npz").read_bytes()
    with np.load(folder / "ring.npz", allow_pickle=False) as archive:
        arrays = {k: archive[k] for k in archive.files if k != "metadata"}
        good_meta = json.loads(archive["metadata"].tobytes())
    if how == "truncate":
        data = good[: where % len(good)]
    elif how == "flip":
        i = where % len(good)
        data = good[:i] + bytes([byte ^ good[i] or 1]) + good[i + 1:]
    elif how == "metadata":
        data = _npz(arrays, json.dumps(meta).encode())
    else:  # valid metadata over arrays of odd shapes and values
        key = sorted(arrays)[where % len(arrays)]
        arrays[key] = np.full((where % 3,) * (where % 4), float(byte - 128) / (where % 7 or 1e-300))
        data = _npz(arrays, json.dumps(good_meta).encode())
    (folder / "fuzz.npz").write_bytes(data)
    check("walk", "fuzz.npz", "--terrain", "slope.json")
    check("margins", "fuzz.npz")


def test_the_fuzz_fixture_files_are_valid(folder):
    assert zipfile.is_zipfile(folder / "ring.npz")
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(["walk", "ring.npz", "--terrain", "slope.json"])
    assert code == 2 and "reached the work" in err.getvalue()
    assert os.path.exists(folder / "slope.json")
