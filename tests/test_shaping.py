"""The shaping loop: a branch that cannot settle stops, and a resumed run does not retry."""

import numpy as np
import pytest

from manifold_control import simulate
from manifold_control.control import ring as ring_mod
from manifold_control.learning import shaping

OPTS = ring_mod.RingOptions(n_pe=10, samples_per_pe=4, settle_strides=10, settle_tol=1e-5)


@pytest.fixture(scope="module")
def start(compass):
    return ring_mod.build_ring(compass, simulate.ZeroPolicy(1), None, compass.default_state(),
                               incline=-0.05, options=OPTS)


def test_a_stopped_branch_is_recorded_and_not_retried_on_resume(compass, start):
    calls, stops = [], []

    def improve(ring, incline, k):
        calls.append(k)
        # a large constant hip torque: the walker falls and cannot settle
        gains = np.zeros_like(np.asarray(ring.params.gains))
        gains[:, 0, :] = 50.0
        return gains, {}

    branch = shaping.shape(compass, start, [-0.06, -0.07], improve, options=OPTS, retries=1,
                           save_stop=stops.append)
    assert calls == [1, 1]  # one retry, then the branch stops at iteration 1
    assert branch.stopped is not None and branch.stopped.startswith("iteration 1 ")
    assert stops == [branch.stopped] and len(branch.rings) == 1
    calls.clear()
    again = shaping.shape(compass, start, [-0.06, -0.07], improve, options=OPTS,
                          load_stop=lambda: stops[0])
    assert calls == [] and again.stopped == branch.stopped and len(again.rings) == 1


def test_a_failed_step_is_halved_and_the_branch_still_reaches_every_incline(compass, start):
    calls, saved = [], {}

    def improve(ring, incline, k):
        calls.append(k)
        # gains that fall on any step longer than 0.006 rad, the passive gait otherwise
        gains = np.zeros_like(np.asarray(ring.params.gains))
        if abs(incline - ring.incline) > 0.006:
            gains[:, 0, :] = 50.0
        return gains, {}

    class Bar:
        n = 0

        def update(self, n):
            self.n += n

    bar = Bar()
    branch = shaping.shape(compass, start, [-0.06, -0.07], improve, options=OPTS, retries=0,
                           halvings=1, save=saved.__setitem__, progress=bar)
    assert branch.stopped is None and bar.n == 2
    assert np.allclose([r.incline for r in branch.rings], [-0.05, -0.055, -0.06, -0.065, -0.07])
    assert calls == [1, 1, 2, 3, 3, 4]  # full step, half step; the rest of the step; ...
    assert [r.report["halvings"] for r in branch.rings[1:]] == [1, 0, 1, 0]
    calls.clear()
    again = shaping.shape(compass, start, [-0.06, -0.07], improve, options=OPTS, halvings=1,
                          load=saved.get)
    assert calls == [] and [r.incline for r in again.rings] == [r.incline for r in branch.rings]
    # without halving, the same branch stops at its first iteration
    assert shaping.shape(compass, start, [-0.06, -0.07], improve, options=OPTS,
                         retries=0).stopped.startswith("iteration 1 ")


def test_a_dead_end_sends_the_branch_back_to_draw_the_ring_before_it_again(compass, start):
    calls, saved = [], {}

    def improve(ring, incline, k, draw=0):
        calls.append((k, draw))
        # iteration 2 falls from the ring of iteration 1 unless that ring is its 2nd redraw
        gains = np.zeros_like(np.asarray(ring.params.gains))
        if k == 2 and ring.report.get("draw", 0) < 2:
            gains[:, 0, :] = 50.0
        return gains, {}

    branch = shaping.shape(compass, start, [-0.06, -0.07], improve, options=OPTS, retries=0,
                           redraws=2, save=saved.__setitem__)
    assert branch.stopped is None
    assert calls == [(1, 0), (2, 0), (1, 1), (2, 0), (1, 2), (2, 0)]
    assert [r.report.get("draw", 0) for r in branch.rings[1:]] == [2, 0]
    assert saved[1] is branch.rings[1] and np.allclose([r.incline for r in branch.rings],
                                                       [-0.05, -0.06, -0.07])
    calls.clear()
    again = shaping.shape(compass, start, [-0.06, -0.07], improve, options=OPTS, redraws=2,
                          load=saved.get)
    assert calls == [] and again.rings[1].report["draw"] == 2
    # one redraw is not enough: the branch stops at iteration 2, saying so
    stopped = shaping.shape(compass, start, [-0.06, -0.07], improve, options=OPTS, retries=0,
                            redraws=1).stopped
    assert stopped.startswith("iteration 2 ") and "drawn 1 more times" in stopped
