"""The run directory's thread map: order, progress and errors."""

import threading
import time
from dataclasses import dataclass

import pytest

from manifold_control.experiments import rundir


@dataclass(frozen=True)
class _Config:
    a: int = 1


class _Bar:
    def __init__(self):
        self.n, self.lock = 0, threading.Lock()

    def update(self, k):
        with self.lock:
            self.n += k


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_map_keeps_the_order_of_its_items(tmp_path, workers):
    run = rundir.RunDir(str(tmp_path / "run"), _Config(), "compass", progress=False,
                        workers=workers)
    bar = _Bar()
    # later items finish first: the results still come back in the items' order
    out = run.map(lambda k: (time.sleep(0.02 * (5 - k)), k * k)[1], list(range(5)), bar)
    assert out == [0, 1, 4, 9, 16]
    assert bar.n == 5


def test_map_raises_the_first_error(tmp_path):
    run = rundir.RunDir(str(tmp_path / "run"), _Config(), "compass", progress=False, workers=2)

    def fn(k):
        if k == 2:
            raise ValueError("piece 2 failed")
        return k

    with pytest.raises(ValueError, match="piece 2 failed"):
        run.map(fn, [0, 1, 2, 3])


def test_a_cached_piece_of_an_older_rule_is_measured_again(tmp_path):
    with rundir.RunDir(str(tmp_path / "run"), _Config(), "compass", progress=False) as run:
        calls = []

        def compute(rule):
            calls.append(rule)
            return {"value": len(calls), "rule": rule}

        piece = "x.json"
        assert run.cached_json(piece, lambda: compute("old"))["value"] == 1
        assert run.cached_json(piece, lambda: compute("old"))["value"] == 1  # read back
        current = lambda d: d.get("rule") == "new"  # noqa: E731
        assert run.cached_json(piece, lambda: compute("new"), current)["value"] == 2
        assert run.cached_json(piece, lambda: compute("new"), current)["value"] == 2
        assert calls == ["old", "new"]
    assert "measured by an older rule" in (tmp_path / "run" / "log.txt").read_text()
