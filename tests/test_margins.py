"""The 10 s margin test's batched walks: padding the batch changes no outcome and is not
counted as experience."""

import numpy as np
import pytest

from manifold_control import profiling, simulate, terrain
from manifold_control.analysis import margins
from manifold_control.walkers import base


def test_walk_inclines_pads_the_batch_without_changing_outcomes(compass):
    x0 = compass.default_state()
    opts = simulate.SimOptions(dt=1e-2)
    # 3 inclines run in a batch of 4 (the last repeated); each outcome is its own walk's
    three = [-0.0525, 0.05, -0.3]
    before = profiling.counter().snapshot().simulated_s
    codes = margins.walk_inclines(compass, simulate.ZeroPolicy(1), None, x0, three,
                                  seconds=3.0, options=opts)
    counted = profiling.counter().snapshot().simulated_s - before
    assert codes.shape == (3,)
    alone = [int(margins.walk_inclines(compass, simulate.ZeroPolicy(1), None, x0, [phi],
                                       seconds=3.0, options=opts)[0]) for phi in three]
    assert codes.tolist() == alone
    # the experience counted is the three walks', not the padding's fourth
    walks = simulate.rollout_batch(
        compass, simulate.ZeroPolicy(1), None, np.tile(x0, (3, 1)),
        ground=terrain.stack([terrain.slope(phi) for phi in three]), seconds=3.0,
        options=simulate.SimOptions(dt=1e-2, early_exit=True), batch_ground=True)
    assert counted == pytest.approx(float(np.sum(walks.time)), rel=1e-9)
    # the passive gait walks its own slope and fails on an uphill and a steep downhill
    assert alone[0] == base.RUNNING and alone[1] != base.RUNNING and alone[2] != base.RUNNING


def test_both_ends_are_refined_in_one_batch_as_each_end_alone(compass):
    """The margins' bisection walks both ends in one batch; each end's result is the
    bisection of that end alone, and a grid passing to both ends of the span needs none."""
    x0, opts, zero = compass.default_state(), simulate.SimOptions(dt=1e-2), simulate.ZeroPolicy(1)
    kw = dict(seconds=3.0, options=opts)
    grid = [-0.05, -0.0, -0.3]  # passing, failing uphill, failing downhill
    both, walks = margins._refine(compass, zero, None, x0, [(grid[0], grid[1]), (grid[0], grid[2])],
                                  2, 3, **kw)
    alone = [margins._refine(compass, zero, None, x0, [end], 2, 3, **kw)[0][0]
             for end in ((grid[0], grid[1]), (grid[0], grid[2]))]
    assert both == alone and walks == 2 * 2 * 3
    assert all(code is not None and code != base.RUNNING for _, _, code in both)
    m = margins.margins(compass, zero, None, x0, center=-0.05, span=(-0.055, -0.045),
                        step=0.005, **kw)
    assert (m.lower, m.upper) == (pytest.approx(-0.055), pytest.approx(-0.045))
    assert (m.lower_fail, m.upper_fail) == (None, None)
    assert m.walks == 3
